"""hybridrl: coupled modelling, control and policy distillation for hybrid rigid-pneumatic arms."""

__version__ = "0.1.0"
