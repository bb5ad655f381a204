"""Ego-centric bird's-eye-view rasterisation (Roach geometry) and the SAVi input image."""
