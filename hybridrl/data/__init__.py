"""Datasets and replay buffers in the one schema every algorithm shares (``schema``)."""

from .schema import (ALL_KEYS, OFFPOLICY_KEYS, SUPERVISED_KEYS, cat, conform, empty, load_dataset,
                     make_buffer, save_buffer, save_dataset, validate)

__all__ = ["ALL_KEYS", "OFFPOLICY_KEYS", "SUPERVISED_KEYS", "cat", "conform", "empty",
           "load_dataset", "make_buffer", "save_buffer", "save_dataset", "validate"]
