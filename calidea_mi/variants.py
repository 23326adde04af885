"""The one place that switches Mitsuba variants.

Every public call that needs a particular variant (a render, a measurement) enters
:func:`use_variant`, which checks the LLVM back end for ``llvm_*`` variants (a libLLVM that
aborts the process is refused with a one-line fix instead), sets the variant and gives the
caller's variant back afterwards. Code that only needs *some* JIT variant (vectorised ray
casts, whatever the colour representation) asks :func:`require_jit_variant` which one to use.

>>> from calidea_mi.variants import use_variant
>>> with use_variant("llvm_ad_spectral") as mi:     # doctest: +SKIP
...     scene = mi.load_dict({"type": "scene"})

Mitsuba 3.9 cannot go back to "no variant" (``mi.set_variant(None)`` is a ``TypeError``, which
is why ``mi.variant_context`` fails on exit when none was set): after a call made with no
variant set, the variant that call used stays active.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

__all__ = ["use_variant", "require_jit_variant", "check_variant", "check_spectral_variant", "is_spectral", "spectral_variant",
           "check_spp", "is_jit", "DEFAULT_JIT_VARIANT", "POLARIZATIONS", "MIN_POLARIZED_SPP"]

#: The JIT variant :func:`require_jit_variant` picks when the active one is scalar (or none).
DEFAULT_JIT_VARIANT = "llvm_ad_rgb"
#: How a measurement models the polarization of unpolarized light (:func:`spectral_variant`)
POLARIZATIONS = ("stokes", "average")
#: the fewest samples of one render pass in a polarized variant (pixels x spp: the probe's and
#: the reciprocal engine's one-pixel films, a 1 x 1 render): a one-lane wavefront there makes
#: Dr.Jit 1.5 abort its loop recording ("loop state variable ... presumed to be constant")
MIN_POLARIZED_SPP = 2


def is_jit(variant: str | None) -> bool:
    """True for a vectorised (``llvm_*`` / ``cuda_*``) variant."""
    return variant is not None and variant.startswith(("llvm_", "cuda_"))


def check_variant(name: str, who: str = "variant") -> str:
    """``name`` if Mitsuba has that variant and its back end works; a one-line error otherwise
    (``ValueError`` for an unknown name, ``RuntimeError`` for an unusable libLLVM)."""
    import mitsuba as mi

    from ._llvm import check_llvm

    if not isinstance(name, str) or name not in mi.variants():
        raise ValueError(f"{who} must be one of Mitsuba's variants ({', '.join(mi.variants())}), "
                         f"got {name!r}")
    if name.startswith("llvm_"):
        check_llvm(strict=True)
    if name.startswith("cuda_"):
        import drjit as dr
        if not dr.has_backend(dr.JitBackend.CUDA):
            raise RuntimeError(f"{who} {name!r} needs an NVIDIA GPU with CUDA, which this machine lacks: use its "
                               f"llvm_ sibling {'llvm_' + name[len('cuda_'):]!r}")
    return name


@contextmanager
def use_variant(name: str, who: str = "variant") -> Iterator:
    """Run a block in Mitsuba variant ``name``; yields the ``mitsuba`` module.

    The LLVM check runs first for ``llvm_*`` variants; the caller's variant is set again on
    exit, also after an exception (if the caller had none, ``name`` stays: Mitsuba cannot unset).
    ``who`` names the parameter in the error for an unknown variant.
    """
    import mitsuba as mi

    check_variant(name, who)
    old = mi.variant()
    if old != name:
        mi.set_variant(name)
    try:
        yield mi
    finally:
        if old is not None and mi.variant() != old:
            mi.set_variant(old)


def require_jit_variant(default: str = DEFAULT_JIT_VARIANT) -> str:
    """The variant to use for code that needs any JIT variant: the active one if it is a JIT
    variant, else ``default`` (checked: the LLVM back end must work). Switches nothing; enter
    ``use_variant(require_jit_variant())`` around the work."""
    import mitsuba as mi

    active = mi.variant()
    return check_variant(active if is_jit(active) else default)


def is_spectral(variant: str) -> bool:
    """Whether the Mitsuba ``variant`` renders spectra (``*_spectral``, ``*_spectral_polarized``)."""
    return isinstance(variant, str) and variant.endswith(("_spectral", "_spectral_polarized"))


def check_spectral_variant(variant: str) -> str:
    """``variant`` if it is a spectral Mitsuba variant (the detector bins need wavelengths)."""
    if not is_spectral(variant):
        raise ValueError(f"variant must be a spectral Mitsuba variant (spectra need wavelengths), got {variant!r}")
    return variant


def spectral_variant(polarization: str = "stokes", variant: str | None = None) -> str:
    """The spectral Mitsuba variant of a measurement that models ``polarization`` (one owner
    for that choice):

    - ``"stokes"``: Stokes vectors through every reflection, exact for unpolarized light (k
      reflections in one plane give (R_s^k + R_p^k) / 2): ``llvm_ad_spectral_polarized``;
    - ``"average"``: each reflection's (R_s + R_p) / 2, the paper's "polarization effects
      discarded" (k reflections: ((R_s + R_p) / 2)^k; the dip's two reflections at 45 deg come
      out 17 % low on the blue sideband): ``llvm_ad_spectral``.

    An explicit ``variant`` (another back end: ``cuda_ad_spectral_polarized``) must be spectral
    and agree with ``polarization``: a one-line ValueError otherwise."""
    from .validate import one_of
    polarization = one_of("polarization", polarization, POLARIZATIONS)
    stokes = polarization == "stokes"
    if variant is None:
        return "llvm_ad_spectral_polarized" if stokes else "llvm_ad_spectral"
    check_spectral_variant(variant)
    if variant.endswith("_polarized") != stokes:
        fix = variant + "_polarized" if stokes else variant[: -len("_polarized")]
        raise ValueError(f"variant {variant!r} does not model polarization={polarization!r}: use variant={fix!r}, "
                         f"or polarization={POLARIZATIONS[stokes]!r}")
    return variant


def check_spp(variant: str, spp: int, what: str = "") -> None:
    """Refuse fewer than :data:`MIN_POLARIZED_SPP` samples per render of a one-pixel film in a
    polarized ``variant`` (``what``: how the caller's own parameters gave ``spp``)."""
    if "polarized" in variant and spp < MIN_POLARIZED_SPP:
        raise ValueError(f"spp must be >= {MIN_POLARIZED_SPP} in the polarized variant {variant!r}{what}, got "
                         f"spp={spp} (a one-sample render crashes inside Dr.Jit; polarization='average' takes 1)")
