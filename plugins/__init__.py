"""Mitsuba 3 plugins of calidea_mi (installed as ``calidea_mi.plugins``).

A Python plugin class binds the Mitsuba variant that is active when it is defined, so each
plugin module exposes ``make(mi)``, building the class for one variant module ``mi``.
:func:`install` registers every plugin for the active variant and, through Mitsuba's variant
callbacks, for each variant set later; :func:`register` does it for one variant on demand.
"""
from __future__ import annotations

import importlib

#: plugin name -> module (inside this package) that defines ``make(mi)``.
PLUGINS: dict[str, str] = {
    "multilayer": "multilayer",
    "rough_multilayer": "rough_multilayer",
    "dimpled_multilayer": "dimpled_multilayer",
}
#: sensor plugin name -> module (inside this package) that defines ``make(mi)``.
SENSORS: dict[str, str] = {
    "telecentric": "telecentric",
}

_registered: set[tuple[str, str]] = set()
_installed = False


def register(variant: str | None = None) -> list[str]:
    """Register all plugins (BSDFs, sensors) for ``variant`` (default: the active one); returns their names."""
    import mitsuba

    variant = variant or mitsuba.variant()
    if variant is None:
        return []
    mi = importlib.import_module(f"mitsuba.{variant}") if variant != mitsuba.variant() else mitsuba
    names = []
    for table, register in ((PLUGINS, mi.register_bsdf), (SENSORS, mi.register_sensor)):
        for name, module in table.items():
            if (variant, name) not in _registered:
                cls = importlib.import_module(f"{__name__}.{module}").make(mi)
                register(name, lambda props, cls=cls: cls(props))
                _registered.add((variant, name))
            names.append(name)
    return names


def _on_variant_change(old, new):
    if new is not None:
        register(new)


def install() -> None:
    """Register for the active variant now and for every variant set from now on (once)."""
    global _installed
    if _installed:
        return
    import mitsuba

    register()
    mitsuba.detail.add_variant_callback(_on_variant_change)
    _installed = True
