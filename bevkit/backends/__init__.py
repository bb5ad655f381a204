"""Backend registry: a backend is chosen by name; its module is imported only when used."""
from __future__ import annotations

import importlib

from bevkit.backends.base import Backend, SimulationError  # noqa: F401

BACKENDS: dict[str, str] = {
    "sumo": "bevkit.backends.sumo.backend:SumoBackend",
    "highway": "bevkit.backends.highway.backend:HighwayBackend",
}


def make_backend(name: str, **options) -> Backend:
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}: use one of {', '.join(BACKENDS)}")
    module, cls = BACKENDS[name].split(":")
    return getattr(importlib.import_module(module), cls)(**options)
