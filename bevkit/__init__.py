"""bevkit: open traffic simulators -> a CarFormer research pipeline."""
__version__ = "0.1.0"
