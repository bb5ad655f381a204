"""Model-ready datasets over a bevkit dataset folder."""
