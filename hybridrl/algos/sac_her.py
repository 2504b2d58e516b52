"""placeholder"""
def run(cfg, ctx):
    raise NotImplementedError
