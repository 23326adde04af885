"""The dips' reflection lobe in closed form: the BRDF of spherical-cap dips on a flat ground
where no light comes back out of the substrate (an absorbing substrate, or the transmitted
light switched off), without Monte Carlo noise (``BrdfSetup(method="analytic")``).

Inside a sphere of radius R every reflection of a path has the same local angle theta, all its
chords lie in one plane through the centre, and each bounce turns the direction by
Delta = pi - 2 theta about that plane's normal. A path of k bounces from the beam's
propagation d into the outgoing o therefore has k Delta = +-psi (mod 2 pi), psi the angle
between d and o: a finite set of candidates, each the image of a ring of impact parameters
b = R sin theta, with the classical cross-section

    dsigma / dOmega = b |db / dpsi| / sin psi = R^2 sin(Delta) / (4 k sin psi)

(one bounce: R^2 / 4, the mirror sphere's uniform scattering). A candidate exists where all its
k hits lie on the cap (below the ground plane z = 0) and the chords before the first and after
the last cross the plane inside the sphere (through the opening): its hits are k consecutive
points, Delta apart, on the great circle of the plane, so this is a test on one arc. Its BRDF is
dsigma/dOmega x I / (a_cell cos theta_i cos theta_o), with I = (R_s^k + R_p^k) / 2 for
unpolarized light (Stokes: one plane of incidence for every bounce) or ((R_s + R_p) / 2)^k
(``polarization="average"``). Nothing above the ground plane shadows or returns light, so the
lattice enters only through the cell area, and the flat ground is the exact delta lobe.

Each outgoing bin is cut into n x n cells in theta and phi, weighted by their exact projected
solid angle, and averaged twice: at the cells' centres (the midpoint rule, the value) and at
their corners. In theta, not sin^2 theta, the lobe's growth as 1 / cos theta_o at the horizon
and as 1 / (pi - psi) at the retro-reflection stays integrable smoothly. The two rules' samples
interleave, so an edge of a path's existence cutting the bin moves them independently; nested
grids (n / 2 against n) alone do not: an edge can cut both at the same share of their points,
and they then agree on a wrong value (measured: 10 % off in a ring at normal incidence, with a
0.1 % error bar). Interleaved rules can agree by chance too, so the error bar is the larger of
their distance and a third of the change from n / 2 (a third: the midpoint rule's error on
smooth parts; across an edge it can understate the error up to 3x), raised to the bin's widest
relative one over its wavelengths. n is doubled (up to ``MAX_PER_AXIS``) where the error bar
exceeds ``TOLERANCE`` of the value, and where it fell more than ``MAX_FALL`` in one halving (the
finer grid saw less than the coarser one); every bin goes to at least ``MIN_PER_AXIS`` cells a
side, those reaching beyond ``GRAZING_DEG`` to ``GRAZING_PER_AXIS`` (and near grazing incidence,
where the whole lobe lies within ~3 (90 - theta_i) of the horizon, those within twice that to
cells (90 - theta_i) / 2 tall: :func:`grazing_cells`). The error bar estimates the
error, it does not bound it: a feature thinner than the grid can hide from every rule
(benchmarks/bench_brdf_analytic.py checks random bins against a finer rule). The bins touching
the retro-reflection are integrated on Duffy triangles with their apex there, refined across
the rays from the apex: near it a path's existence depends on the direction of approach only,
so its edges run along those rays. A dip is a body of revolution: a lobe turned by whole
outgoing steps is the same lobe rolled, so a table's azimuths share few lobes (kept per
process), and at normal incidence one column of azimuth bins serves all. The tests compare the
lobe with the forward engine's (tests/test_brdf_analytic.py).
"""
from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["analytic_brdf", "check_analytic", "TOLERANCE", "MAX_PER_AXIS"]

#: error bar (relative to the value) below which a bin's quadrature stops refining
TOLERANCE = 0.01
#: finest base grid, cells per bin axis (a caustic's bin may need it)
MAX_PER_AXIS = 512
#: Duffy squares per side of the triangles at the retro-reflection to begin with (4 x 4 Gauss
#: points each)
RETRO_SPLIT = 16
#: the most Duffy squares a triangle (an axis doubled while the error bar exceeds TOLERANCE)
MAX_RETRO_SQUARES = 16 * 1024
#: every bin is refined to at least this many cells a side (so that its error bar's fall from
#: the first grid is checked: MAX_FALL); measured at normal incidence, theta_o 12-14 deg, where
#: an existence edge meets the 4-cell grid's points: 1.9 % off with a 0.5 % error bar at 4
MIN_PER_AXIS = 8
#: outgoing bins reaching beyond this polar angle [deg] are refined to at least
#: GRAZING_PER_AXIS cells a side, whatever their first error bar says: near the horizon the
#: paths of many bounces make features thinner than the first grid, which both rules can miss
#: (measured at 87.5 deg incidence: 2 % of a bin, with both rules agreeing to 2e-4 at 4 and 8)
GRAZING_DEG = 80.0
GRAZING_PER_AXIS = 16
#: near grazing incidence the whole lobe lies within ~3 (90 - theta_i) of the horizon (measured
#: by the forward engine in 0.5-deg rows: 85-90 deg at theta_i 87.5, 87-90 at 89, 88.5-90 at 89.5,
#: 89.5-90 at 89.9), a band every rule of a coarser grid can miss entirely (10-deg bins at 89.9:
#: 16 cells a side saw none of it, 55 % of the lobe, with a 0.5 % error bar); so the grazing bins'
#: cells are at most this share of (90 - theta_i) tall (:func:`grazing_cells`)
GRAZING_BAND_SHARE = 0.5
#: the bins held to that reach above 90 - GRAZING_BAND_REACH x (90 - theta_i) deg (the others
#: keep GRAZING_PER_AXIS: at 89.99 deg all of 80-88 had been pushed to 512 cells, 13x the time)
GRAZING_BAND_REACH = 6.0
#: the wavelengths above this share of the lobe's peak set a bin's relative error bar at all of
#: its wavelengths (:func:`_widest_over_wavelengths`)
WIDEST_FLOOR = 1e-2
#: the most an error bar may fall in one halving of the cells for its bin to settle
MAX_FALL = 16.0
#: bins below this share of the lobe's peak are not refined (their error bars say so)
REFINE_FLOOR = 1e-3
#: local-angle nodes of the spectral powers' grid (0.09 deg; linear interpolation: 1.4e-5 in R;
#: in R^k more near 90 deg, 3e-3 at k = 16 on the last node, where such paths carry ~nothing)
THETA_NODES = 1025
#: options of the forward engine the closed form reads; the others do not apply to it
OPTIONS = ("transmission", "max_bounces")


def check_analytic(setup, options: dict, method: str = "analytic", incidences_deg=()) -> int:
    """Refuse, before any work, what the closed form cannot measure; returns max_bounces. The
    transmitted light: as the forward engine decides (followed by default into a non-dispersive
    lossless substrate), the closed form cannot follow it, so it needs that light lost anyway
    (an absorbing or dispersive substrate: the engine books it as lost) or switched off.
    ``method`` names the caller in the messages (the hybrid checks its closed-form part here);
    each of ``incidences_deg`` must not be too grazing for the bins (:func:`grazing_cells`)."""
    from ..resources import available_memory_bytes
    from ..validate import boolean, whole_number
    bad = [k for k in options if k not in OPTIONS]
    if bad:
        raise TypeError(f"method='analytic' takes no option {bad[0]!r} (it has no rays; options: "
                        f"{', '.join(OPTIONS)})")
    from ..spectrometer.forward import substrate_light_followed
    transmission = options.get("transmission")
    if transmission is not None:
        boolean("transmission", transmission)
    sub = setup.stack.substrate
    # (as the engine decides, refusing a lossless dispersive substrate's light unless left out;
    # light refracted into a flat sample never returns)
    from ..spectrometer.sample import substrate_path_um
    followed = substrate_light_followed([setup.stack], setup.spectral_bins(), transmission, setup.flat,
                                        None if setup.flat else substrate_path_um(setup.surface))
    if followed and not setup.flat:
        raise ValueError("method='analytic' has no light coming back out of the substrate: it needs an absorbing "
                         "substrate or the transmitted light switched off (transmission=False; calidea brdf "
                         f"--no-transmission); this stack's substrate {sub.name} is lossless, and "
                         "method='hybrid' (the closed form plus that light by Monte Carlo) or 'monte_carlo' "
                         "follows the light it sends back")
    if setup.surface.radius_jitter_um != 0:
        raise ValueError(f"method={method!r} measures the nominal dip: radius_jitter_um must be 0, got "
                         f"{setup.surface.radius_jitter_um:g} (method='monte_carlo' measures the jittered cell)")
    if setup.preset is not None:
        raise ValueError("method='analytic' uses no mesh: drop preset (and triangles_per_cell, normals)"
                         if method == "analytic" else
                         f"method={method!r} measures the air light on exact spheres: drop preset (its Monte Carlo "
                         f"part takes triangles_per_cell)")
    need = 8.0 * 3 * 6 * len(setup.directions) * len(setup.spectral_bins())      # parts x (value, error, 3 rules, widening)
    if need > 0.8 * available_memory_bytes():
        raise ValueError(f"theta_step_deg {setup.theta_step_deg:g} and phi_step_deg {setup.phi_step_deg:g} with "
                         f"bin_width_nm {setup.bin_width_nm:g} need ~{need / 2 ** 30:.1f} GiB for the closed form's "
                         f"sums: use coarser steps or wider bins")
    from .brdf import MAX_BOUNCES
    max_bounces = whole_number("max_bounces", options.get("max_bounces", MAX_BOUNCES), 1, 64)
    for theta in () if setup.flat else incidences_deg:
        grazing_cells(float(theta), setup.theta_step_deg)
    return max_bounces


def grazing_cells(theta_i_deg: float, theta_step_deg: float) -> int:
    """Cells a side (a power of 2, at least GRAZING_PER_AXIS) the bins near the horizon
    (:func:`band_deg`) need at incidence ``theta_i_deg`` for outgoing bins ``theta_step_deg``
    tall: a cell at most GRAZING_BAND_SHARE x (90 - theta_i) tall. A ValueError naming both,
    and a step (a divisor of 90) and an incidence that work, where that takes more than
    MAX_PER_AXIS."""
    band = GRAZING_BAND_SHARE * (90.0 - float(theta_i_deg))
    need = max(GRAZING_PER_AXIS, 2 ** math.ceil(math.log2(max(theta_step_deg / band, 1.0))))
    if need > MAX_PER_AXIS:
        step = 90.0 / math.ceil(90.0 / (MAX_PER_AXIS * band))
        theta = math.floor((90.0 - theta_step_deg / (MAX_PER_AXIS * GRAZING_BAND_SHARE)) * 1e4) / 1e4
        raise ValueError(f"incidence_deg {theta_i_deg:g} is too grazing for the closed form with theta_step_deg "
                         f"{theta_step_deg:g}: its lobe lies within ~{3 * (90.0 - theta_i_deg):.2g} deg of the "
                         f"horizon, thinner than {MAX_PER_AXIS} cells of a bin resolve; use theta_step_deg {step:g} "
                         f"(or a smaller divisor of 90) or incidence_deg <= {theta:.4f}")
    return need


def band_deg(theta_i_deg: float) -> float:
    """The polar angle [deg] beyond which the lobe's grazing band may lie: GRAZING_BAND_REACH x
    (90 - theta_i) from the horizon (twice the ~3 x measured)."""
    return 90.0 - GRAZING_BAND_REACH * (90.0 - float(theta_i_deg))


def towards(theta_deg: float, phi_deg: float) -> np.ndarray:
    """Unit vector of the direction (theta, phi) [deg] (polar angle from +z, azimuth from +x)."""
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


#: spectral powers kept per process (every lobe of a table shares them): key -> array
_POWERS: dict = {}


def spectral_powers(stack, nodes_nm, weights, n_bins: int, max_bounces: int, model: str) -> np.ndarray:
    """(max_bounces, THETA_NODES, n_bins): the power a path of k bounces keeps, per local angle
    of the grid (uniform in [0, 90] deg) and wavelength bin: (R_s^k + R_p^k) / 2 (``"stokes"``)
    or ((R_s + R_p) / 2)^k (``"average"``) at each node, then averaged over the bin's nodes.
    They do not depend on the incidence: computed once per process and stack (the last few
    kept; a read-only array)."""
    nodes_nm, weights = np.asarray(nodes_nm, dtype=np.float64), np.asarray(weights, dtype=np.float64)
    key = (stack.to_json(indent=None), nodes_nm.tobytes(), weights.tobytes(), n_bins, max_bounces, model)
    return _kept(_POWERS, key, lambda: _spectral_powers(stack, nodes_nm, weights, n_bins, max_bounces, model))


def _kept(cache: dict, key, compute):
    """``cache[key]``, computed by ``compute()`` the first time; the cache keeps the last
    ``LOBE_CACHE_SIZE`` entries (this process's lobes and spectral powers)."""
    if key not in cache:
        cache[key] = compute()
        while len(cache) > LOBE_CACHE_SIZE:
            cache.pop(next(iter(cache)))
    return cache[key]


def _spectral_powers(stack, nodes_nm, weights, n_bins: int, max_bounces: int, model: str) -> np.ndarray:
    """:func:`spectral_powers`, computed (read-only: the cache shares it)."""
    theta = np.linspace(0.0, 90.0, THETA_NODES)
    Rs, Rp = (stack.reflectance(nodes_nm[None, :], theta[:, None], polarization=p) for p in ("s", "p"))
    out = np.empty((max_bounces, THETA_NODES, n_bins))
    for k in range(1, max_bounces + 1):
        power = 0.5 * (Rs ** k + Rp ** k) if model == "stokes" else (0.5 * (Rs + Rp)) ** k
        out[k - 1] = (power * weights).reshape(THETA_NODES, n_bins, -1).sum(axis=-1)
    out.flags.writeable = False
    return out


def _plane(d, o):
    """Per outgoing direction: psi (angle from d), and the z components of the plane basis
    (e_a = d, e_b = the part of o normal to d, normalized)."""
    cos_psi = np.clip(o @ d, -1.0, 1.0)
    w = o - cos_psi[:, None] * d
    sin_psi = np.linalg.norm(w, axis=1)
    e_bz = np.where(sin_psi > 0, w[:, 2] / np.maximum(sin_psi, 1e-300), 0.0)
    return np.arctan2(sin_psi, cos_psi), sin_psi, e_bz


def _arc(d_z, e_bz, centre_z, radius):
    """The great circle's arc below the plane z = 0: (its start alpha, length) per direction, in
    the plane's angle (alpha = 0 along d): z(alpha) = centre_z + R rho cos(alpha - alpha*)."""
    rho = np.hypot(d_z, e_bz)
    alpha_star = np.arctan2(e_bz, d_z)
    c0 = np.clip(-centre_z / (radius * np.maximum(rho, 1e-300)), -1.0, 1.0)
    gamma = np.arccos(c0)
    return alpha_star + gamma, 2 * math.pi - 2 * gamma


def _candidates(psi, k):
    """(sense, Delta) arrays of the k-bounce candidates: k Delta = psi + 2 pi m (sense +1) or
    2 pi m - psi (sense -1). A cap's arc below the plane is at most half the great circle (its
    centre is not below the plane), so its k hits span (k - 1) Delta < pi: at most two
    candidates per k (m = 0 and m = 1)."""
    limit = math.pi if k == 1 else math.pi / (k - 1)
    out = [(1.0, psi / k), (-1.0, (2 * math.pi - psi) / k)]
    return [(s, delta) for s, delta in out if np.any((delta > 0) & (delta < limit))]


def _arc_offsets(arc_start, arc_length):
    """Per direction and sense (+1, -1), c in [0, 2 pi) such that the first hit's place on the
    arc (along the sense, from the arc's end it enters by) is x = c + Delta / 2 (mod 2 pi): the
    first hit is at alpha_1 = s (Delta / 2 + pi / 2) + pi."""
    two_pi = 2 * math.pi
    return {1.0: np.mod(1.5 * math.pi - arc_start, two_pi),
            -1.0: np.mod(arc_start + arc_length - 0.5 * math.pi, two_pi)}


def _existing(c, delta, k, arc_length):
    """Indices of the directions whose k hits (Delta apart from x = c + Delta / 2 along the
    arc, :func:`_arc_offsets`) lie on the arc below the plane, with the chords before the first
    and after the last leaving it (through the opening). The first test (the entry chord starts
    within one Delta of the arc's end: x < Delta) passes few directions at high k, and needs no
    wrap: the others are tested on those only."""
    two_pi = 2 * math.pi
    half = 0.5 * delta
    idx = np.nonzero((c < half) | (c >= two_pi - half))[0]
    x, delta, arc = c[idx] + half[idx], delta[idx], arc_length[idx]
    x = np.where(x >= two_pi, x - two_pi, x)
    gap = two_pi - arc
    last = x + k * delta
    ok = (delta > 0) & (delta < math.pi) & (delta - x < gap) & (x + (k - 1) * delta < arc) & (last >= arc) \
        & (last - arc < gap)
    return idx[ok]


def _means(o, weight, n_sub, d, geo, powers):
    """(3 parts: one, two, three or more bounces; len(o) / n_sub bins, n_wl): the lobe averaged
    over each run of ``n_sub`` rows of ``o`` with ``weight`` (summing to 1 over each run). The
    geometry of every path goes into one sparse matrix per bounce count over (run, local
    angle), which the spectral powers then multiply: no per-path spectra."""
    from scipy.sparse import csr_matrix
    radius, centre_z, cell_area, cos_i = geo
    n_bins = len(o) // n_sub
    psi, sin_psi, e_bz = _plane(d, o)
    arc_start, arc_length = _arc(d[2], e_bz, centre_z, radius)
    offsets = _arc_offsets(arc_start, arc_length)
    scale = weight / (cell_area * cos_i * o[:, 2])
    row_of = np.arange(len(o)) // n_sub
    step = 90.0 / (THETA_NODES - 1)
    out = np.zeros((3, n_bins, powers.shape[-1]))
    for k in range(1, len(powers) + 1):
        rows, cols, vals = [], [], []
        for sense, delta in _candidates(psi, k):
            ok = _existing(offsets[sense], delta, k, arc_length)
            ok = ok[sin_psi[ok] > 1e-9]
            if not len(ok):
                continue
            dl = delta[ok]
            value = radius ** 2 * np.sin(dl) / (4 * k * sin_psi[ok]) * scale[ok]
            t = np.degrees(0.5 * (math.pi - dl)) / step                  # local angle on the grid
            i = np.minimum(t.astype(np.int64), THETA_NODES - 2)
            w = t - i
            rows += [row_of[ok]] * 2
            cols += [i, i + 1]
            vals += [value * (1 - w), value * w]
        if rows:
            W = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(n_bins, THETA_NODES))
            out[min(k, 3) - 1] += W @ powers[k - 1]
    return out


def _directions(T, P):
    """Unit vectors (N, 3) of the polar angles ``T`` and azimuths ``P`` [rad] (broadcast, raveled).
    The sines and cosines are taken before broadcasting: a bin's n x n cells need 2n of them,
    not 4 n^2 (the same values)."""
    sin_t, cos_t, sin_p, cos_p = np.sin(T), np.cos(T), np.sin(P), np.cos(P)
    x, y = sin_t * cos_p, sin_t * sin_p
    return np.stack([x, y, np.broadcast_to(cos_t, x.shape)], axis=-1).reshape(-1, 3)


def _bin_rules(te, pe, bins, n, evaluate, chunk=1 << 17):
    """Two quadratures of each bin's mean over projected solid angle on its n x n cells (theta
    and phi uniform, each cell weighted by its exact projected solid angle): the midpoint rule
    (the cells' centres) and the corner rule (each cell's four corners, weighted by
    sin theta cos theta: 0 at the pole and the horizon, where the lobe's 1 / theta and
    1 / cos theta would otherwise enter it unweighted). Their samples interleave, so an edge of
    a path's existence that cuts the bin shifts them independently; on smooth parts their
    errors have opposite signs, the midpoint's the smaller. The rules' weights go into
    ``evaluate`` (which sums them per bin), so no per-sample spectra are formed. Returns both,
    (3, len(bins), n_wl) each."""
    frac = np.arange(n + 1) / n
    per = max(1, chunk // (2 * (n + 1) ** 2))
    mid, corner = [], []
    for start in range(0, len(bins), per):
        sel = bins[start:start + per]
        t = te[sel, 0:1] + frac * (te[sel, 1] - te[sel, 0])[:, None]                # (m, n + 1)
        p = pe[sel, 0:1] + frac * (pe[sel, 1] - pe[sel, 0])[:, None]
        tc, pc = 0.5 * (t[:, 1:] + t[:, :-1]), 0.5 * (p[:, 1:] + p[:, :-1])
        weight = 0.5 * np.diff(np.sin(t) ** 2, axis=1)[:, :, None] * np.diff(p, axis=1)[:, None, :]
        weight /= weight.sum(axis=(1, 2), keepdims=True)                           # (m, n, n)
        mid.append(evaluate(_directions(tc[:, :, None], pc[:, None, :]), weight.ravel(), n * n))
        cw = np.broadcast_to((np.sin(t) * np.cos(t))[:, :, None], (len(sel), n + 1, n + 1))
        cell_cw = cw[:, :-1, :-1] + cw[:, 1:, :-1] + cw[:, :-1, 1:] + cw[:, 1:, 1:]
        share = weight / np.maximum(cell_cw, 1e-300)
        spread = np.zeros(cw.shape)
        for a in (slice(None, -1), slice(1, None)):
            for b in (slice(None, -1), slice(1, None)):
                spread[:, a, b] += share
        corner.append(evaluate(_directions(t[:, :, None], p[:, None, :]), (cw * spread).ravel(), (n + 1) ** 2))
    return np.concatenate(mid, axis=1), np.concatenate(corner, axis=1)


def bin_edges_rad(theta_edges_deg, phi_edges_deg):
    """(theta edges, phi edges) [rad], (n_t n_p, 2) each, of the bins of a theta x phi grid,
    bin k = i_theta n_phi + i_phi (the goniometer's order)."""
    theta_edges_deg, phi_edges_deg = np.asarray(theta_edges_deg, float), np.asarray(phi_edges_deg, float)
    n_t, n_p = len(theta_edges_deg) - 1, len(phi_edges_deg) - 1
    te = np.repeat(np.stack([theta_edges_deg[:-1], theta_edges_deg[1:]], 1), n_p, axis=0)
    pe = np.tile(np.stack([phi_edges_deg[:-1], phi_edges_deg[1:]], 1), (n_t, 1))
    return np.radians(te), np.radians(pe)


def retro_touching(te, pe, retro):
    """Indices of the bins (theta and phi edges ``te``, ``pe`` [rad]) that touch the direction
    ``retro`` (theta, phi [rad], phi in [0, 2 pi)), across the 0 / 360 deg seam too."""
    t0, p0 = retro
    in_theta = (te[:, 0] <= t0) & (t0 <= te[:, 1])
    in_phi = ((pe[:, 0] <= p0) & (p0 <= pe[:, 1])) | ((pe[:, 0] <= p0 + 2 * math.pi) & (p0 + 2 * math.pi <= pe[:, 1]))
    return np.nonzero(in_theta & in_phi)[0]


def _retro_mean(te, pe, b, retro, evaluate, split_u, split_v, m=4):
    """Mean (3, n_wl) of bin ``b``, which touches the retro-reflection direction ``retro``
    (theta, phi [rad]: back towards the light), where every path of two or more bounces grows
    as 1 / (pi - psi): the bin is cut into triangles with their apex there, each integrated in
    Duffy's coordinates (u along the rays from the apex: the Jacobian's u cancels the
    singularity; v across them) on split_u x split_v squares of m x m Gauss-Legendre points.
    Near the apex a path's plane, and so its existence, depends on the direction of approach
    only: the edges there run along u, and v is the axis that needs the points."""
    x, gw = np.polynomial.legendre.leggauss(m)
    nodes = lambda n: (((np.arange(n)[:, None] + 0.5 * (x + 1)) / n).ravel(), np.tile(0.5 * gw / n, n))  # noqa: E731
    (xu, wu), (xv, wv) = nodes(split_u), nodes(split_v)
    U, V = np.meshgrid(xu, xv, indexing="ij")
    W = np.outer(wu, wv) * U                                        # Duffy's Jacobian (x the base)
    t0 = retro[0]
    p0 = retro[1] + (2 * math.pi if retro[1] < pe[b, 0] else 0.0)   # the bin across the 0/360 seam
    corners = [(te[b, 0], pe[b, 0]), (te[b, 1], pe[b, 0]), (te[b, 1], pe[b, 1]), (te[b, 0], pe[b, 1])]
    psa = 0.5 * (np.sin(te[b, 1]) ** 2 - np.sin(te[b, 0]) ** 2) * (pe[b, 1] - pe[b, 0])
    o, g = [], []
    for (ta, pa), (tb, pb) in zip(corners, corners[1:] + corners[:1]):
        area2 = abs((ta - t0) * (pb - p0) - (tb - t0) * (pa - p0))     # twice the triangle's area
        if area2 <= 0:
            continue
        T = t0 + U * (ta + V * (tb - ta) - t0)
        P = p0 + U * (pa + V * (pb - pa) - p0)
        o.append(_directions(T, P))
        g.append((W * area2 * np.sin(T) * np.cos(T) / psa).ravel())
    return evaluate(np.concatenate(o), np.concatenate(g), sum(len(w) for w in g))[:, 0]


def _retro_bin(te, pe, b, retro, evaluate, peak):
    """(mean, error bar), each (3, n_wl), of the retro-reflection bin ``b`` by
    :func:`_retro_mean`: the error bar is the sum of the changes from halving the squares along
    u and along v; the axis with the larger change is doubled while the error bar exceeds
    TOLERANCE (up to MAX_RETRO_SQUARES squares a triangle)."""
    mean = lambda su, sv: _retro_mean(te, pe, b, retro, evaluate, su, sv)  # noqa: E731
    su = sv = RETRO_SPLIT
    f, f_u, f_v = mean(su, sv), mean(su // 2, sv), mean(su, sv // 2)
    while True:
        change_u, change_v = np.abs(f - f_u), np.abs(f - f_v)
        err = change_u + change_v
        if 2 * su * sv > MAX_RETRO_SQUARES or not len(_unsettled(f[:, None], err[:, None], np.arange(1), peak)):
            return f, err
        if change_u.sum() > change_v.sum():
            su, f_u = 2 * su, f
            f, f_v = mean(su, sv), mean(su, sv // 2)
        else:
            sv, f_v = 2 * sv, f
            f, f_u = mean(su, sv), mean(su // 2, sv)


def _relative_error(fine, err, bins, peak, floor=REFINE_FLOOR, errors_count: bool = True):
    """Per bin of ``bins``, its largest error bar relative to the value over the wavelengths
    where the value (or with ``errors_count``, its error bar) is above ``floor`` of the lobe's
    peak (0 where none is), relative to at least that floor. For refinement the error bar
    counts: a bin whose midpoints all missed the light that its corners saw had been called
    settled at 0 (0 +- 1.25 where the lobe's brightest bin is 0.85, on a 1-um cap at 70 deg)."""
    total, total_err = fine[:, bins].sum(axis=0), err[:, bins].sum(axis=0)
    counted = (total > floor * peak) | ((total_err > floor * peak) if errors_count else False)
    return np.where(counted, total_err / np.maximum(total, floor * peak), 0.0).max(axis=1)


def _unsettled(fine, err, bins, peak):
    """Those of ``bins`` whose error bar exceeds TOLERANCE of the value at some wavelength,
    where the value is above REFINE_FLOOR of the lobe's peak."""
    return bins[_relative_error(fine, err, bins, peak) > TOLERANCE]


def _error_bar(mid, corner, coarse):
    """The error bar of the midpoint rule ``mid`` on n x n cells: its distance to the corner
    rule, or a third of its change from n / 2 (the midpoint rule's error falls 4x per halving
    where the lobe is smooth), whichever is larger. Either alone can vanish by chance where an
    edge of a path's existence cuts the bin (measured: both rules within 6e-5 of each other,
    0.9 % off, at 16 cells a side)."""
    return np.maximum(np.abs(mid - corner), np.abs(mid - coarse) / 3.0)


def _widest_over_wavelengths(fine, err, peak):
    """Error bars (3, n_bins, n_wl) raised so that the total's is at least the bin's largest
    relative one (over the wavelengths where it is above WIDEST_FLOOR of the peak) times the
    value, the raise shared among the parts by their values (the total's largest relative error
    bar stays the one refinement held to TOLERANCE). The quadrature's error is geometric, but
    the paths of a bin carry different spectra, so the two rules' difference can cross zero at
    some wavelength and understate the error there (measured at 30 deg: 3 of 150 strong bins
    off by 5 to 16 error bars, at most 0.6 %)."""
    total, total_err = fine.sum(axis=0), err.sum(axis=0)
    # (the values' wavelengths only: a faint wavelength's error bar had widened a bright one's)
    rel = _relative_error(fine, err, np.arange(fine.shape[1]), peak, WIDEST_FLOOR, errors_count=False)[:, None]
    deficit = np.maximum(rel * total - total_err, 0.0)          # shared among the parts by value
    return err + deficit[None] * fine / np.where(total > 0, total, 1.0)[None]


def _adaptive(theta_edges, phi_edges, evaluate, retro=None, per_axis=4, band=(GRAZING_PER_AXIS, 90.0)):
    """Bin averages of the three parts (3, n_wl, n_t, n_p), their error bars and the finest
    grid: the midpoint rule on n x n cells, its error bar :func:`_error_bar`; n doubled (up to
    MAX_PER_AXIS; at least to MIN_PER_AXIS, to GRAZING_PER_AXIS beyond GRAZING_DEG, and to
    ``band = (cells, polar angle [deg])`` for the bins reaching beyond that angle) in the
    bins where that exceeds TOLERANCE of the value or fell more than MAX_FALL in the last
    halving, then each bin's widest relative error bar over its wavelengths. The bins touching the
    retro-reflection ``retro`` (theta, phi [rad]; None: none off the pole) are Duffy's
    (:func:`_retro_bin`)."""
    n_t, n_p = len(theta_edges) - 1, len(phi_edges) - 1
    te, pe = bin_edges_rad(theta_edges, phi_edges)
    every = np.arange(n_t * n_p)
    coarse = _bin_rules(te, pe, every, per_axis // 2, evaluate)[0]
    fine, other = _bin_rules(te, pe, every, per_axis, evaluate)
    err = _error_bar(fine, other, coarse)
    # (the values' peak: with the error bars in it, a grazing bin's first large one had raised
    # every floor, and bins near 1 % of the peak stayed coarse, 10 % off, at 87.5 deg)
    peak = max(float(fine.sum(axis=0).max()), 1e-300)
    touch = retro_touching(te, pe, retro) if retro is not None else every[:0]
    regular = np.setdiff1d(every, touch)                               # (Duffy's integrated below)
    grazing = regular[te[regular, 1] > math.radians(GRAZING_DEG)]
    in_band = regular[te[regular, 1] > math.radians(band[1])]
    todo = _unsettled(fine, err, regular, peak)
    fell_from = fell_to = np.zeros(len(todo))
    forced = lambda n: (regular if n <= MIN_PER_AXIS else grazing if n <= GRAZING_PER_AXIS  # noqa: E731
                        else in_band if n <= band[0] else every[:0])
    while per_axis < MAX_PER_AXIS and (len(todo) or len(forced(2 * per_axis))):
        per_axis *= 2
        todo = np.union1d(todo, forced(per_axis))
        # (the fall is judged on the values' wavelengths: a bin first seen at this grid had
        # "fallen" from an error bar over the floor, kept refining, and had its bar raised)
        before = _relative_error(fine, err, todo, peak, errors_count=False)
        coarse = fine[:, todo]
        fine[:, todo], other = _bin_rules(te, pe, todo, per_axis, evaluate)
        err[:, todo] = _error_bar(fine[:, todo], other, coarse)
        after = _relative_error(fine, err, todo, peak, errors_count=False)
        unsettled = _relative_error(fine, err, todo, peak) > TOLERANCE
        # a bin settles only where its error bar fell plausibly (a halving of the cells divides a
        # smooth bin's error by 4, an edge's by 2): a fall of more than MAX_FALL means that this
        # grid missed what the last one saw (measured: 7e-2 -> 4e-3 at 8 cells, still 1.7 % off)
        keep = unsettled | (after * MAX_FALL < before)
        todo, fell_from, fell_to = todo[keep], before[keep], after[keep]
    if len(todo):       # left at MAX_PER_AXIS: an error bar that fell too far keeps a MAX_FALL share
        raise_by = np.maximum(1.0, fell_from / MAX_FALL / np.maximum(fell_to, 1e-300))
        err[:, todo] *= raise_by[None, :, None]
    for b in touch:
        fine[:, b], err[:, b] = _retro_bin(te, pe, b, retro, evaluate, peak)
    err = _widest_over_wavelengths(fine, err, peak)
    shape = (3, n_t, n_p, fine.shape[-1])
    return fine.reshape(shape).transpose(0, 3, 1, 2), err.reshape(shape).transpose(0, 3, 1, 2), per_axis


def turn(theta_i_deg: float, phi_i_deg: float, step_deg: float) -> tuple:
    """(q, r): the incidence's lobe is the one at azimuth r in [0, step) rolled by q outgoing
    azimuth steps (normal incidence: every azimuth has the lobe of r = 0, unrolled)."""
    if theta_i_deg == 0.0:
        return 0, 0.0
    q = math.floor(phi_i_deg / step_deg + 1e-9)
    return q, round(phi_i_deg - q * step_deg, 9)


#: lobes kept per process (a table's incidences of one theta_i share them): key -> arrays
_LOBES: dict = {}
LOBE_CACHE_SIZE = 4


def lobe_evaluator(setup, theta_i_deg: float, phi_i_deg: float, max_bounces: int):
    """``evaluate(o, weight, n_sub)``: the lobe of ``setup``'s dips at one incidence, averaged
    over runs of ``n_sub`` directions ``o`` with ``weight`` (:func:`_means`), its spectral
    powers computed once; paths of up to ``max_bounces`` reflections (no default: a check
    against a file must follow its paths as far, and the BRDF's default has changed before)."""
    from ..spectrometer.forward import gauss_legendre_nodes
    surface, bins = setup.surface, setup.spectral_bins()
    nodes, weights = gauss_legendre_nodes(bins, setup.nodes_per_bin())
    R = surface.sphere_radius_um
    geo = (R, R - surface.dip_depth_um, surface.periodic_cell().area_um2, math.cos(math.radians(theta_i_deg)))
    powers = spectral_powers(setup.stack, nodes, weights, len(bins), max_bounces, setup.polarization)
    d = -towards(theta_i_deg, phi_i_deg)
    return lambda o, weight, n_sub: _means(o, weight, n_sub, d, geo, powers)


def _lobe(setup, theta_i_deg: float, phi_i_deg: float, max_bounces: int):
    """(parts, error bars (3, n_wl, n_t, n_p), finest n) of the lobe at one incidence, each bin
    its cell's mean (:meth:`~.goniometer.HemisphereBins.pooled`; an error bar the mean of its
    cell's: the mean's quadrature error is at most that). A dip is
    a body of revolution, so turning the incidence by whole outgoing azimuth steps turns the
    lobe with it: the lobe at phi_i = q step + r is the one at r rolled by q bins, computed once
    per (theta_i, r) and kept (``LOBE_CACHE_SIZE`` per process); at normal incidence one column
    of azimuth bins serves all."""
    step = float(setup.phi_step_deg)
    q, r = turn(theta_i_deg, phi_i_deg, step)
    surface = setup.surface
    key = (setup.stack.to_json(indent=None), surface.radius_um, surface.period_um, surface.lattice,
           surface.periodic_cell().area_um2, surface.dip_depth_um, setup.theta_step_deg, step, setup.wavelength_min_nm,
           setup.wavelength_max_nm, setup.bin_width_nm, setup.polarization, float(theta_i_deg), r, max_bounces)
    parts, err, per_axis = _kept(_LOBES, key, lambda: _lobe_at(setup, theta_i_deg, r, max_bounces))
    dirs = setup.directions
    return dirs.pooled(np.roll(parts, q, axis=-1)), dirs.pooled(np.roll(err, q, axis=-1)), per_axis


def _lobe_at(setup, theta_i_deg: float, phi_i_deg: float, max_bounces: int):
    """:func:`_lobe` computed, unturned; lit along its axis, the dip's lobe has every azimuth
    bin alike: one column, repeated (at the pole the theta weights suffice: no Duffy bins)."""
    dirs = setup.directions
    evaluate = lobe_evaluator(setup, theta_i_deg, phi_i_deg, max_bounces)
    theta_edges, phi_edges = np.asarray(dirs.theta_edges_deg), np.asarray(dirs.phi_edges_deg)
    if theta_i_deg > 0:
        return _adaptive(theta_edges, phi_edges, evaluate, (math.radians(theta_i_deg), math.radians(phi_i_deg)),
                         band=(grazing_cells(theta_i_deg, setup.theta_step_deg), band_deg(theta_i_deg)))
    column, column_err, per_axis = _adaptive(theta_edges, phi_edges[:2], evaluate, None)
    n_phi = len(phi_edges) - 1
    return np.repeat(column, n_phi, axis=-1), np.repeat(column_err, n_phi, axis=-1), per_axis


def nominal_flat_share(setup) -> float:
    """The flat ground's share of the cell with exact circular openings, 1 - pi r^2 / a_cell
    (1 for the flat stack): the closed form's, not the mesh's polygon."""
    surface = setup.surface
    return 1.0 if setup.flat else 1.0 - math.pi * surface.radius_um ** 2 / surface.periodic_cell().area_um2


def analytic_brdf(theta_i_deg, phi_i_deg, setup, components: bool, options: dict):
    """One incidence of the BRDF file (the layout of :func:`~calidea_mi.multiscale.brdf.brdf`)
    from the closed form: see the module docstring."""
    from ..spectrometer.forward import bin_mean_reflectance
    from .brdf import COMPONENTS, one_incidence
    t0 = time.perf_counter()
    max_bounces = check_analytic(setup, options, incidences_deg=(theta_i_deg,))
    n_wl = len(setup.spectral_bins())
    share = nominal_flat_share(setup)
    dirs = setup.directions
    if setup.flat:
        parts = err = np.zeros((3, n_wl, len(dirs.theta_deg), len(dirs.phi_deg)))
        per_axis = 0
    else:
        parts, err, per_axis = _lobe(setup, float(theta_i_deg), float(phi_i_deg), max_bounces)
    psa = dirs.projected_solid_angle()
    f, f_err = parts.sum(axis=0), err.sum(axis=0)
    R_bins = bin_mean_reflectance(setup.stack, setup.spectral_bins(), theta_i_deg)
    lobes = {"brdf": (f, f_err)}
    if components:
        lobes.update({f"brdf_{name}": (parts[c], err[c]) for c, name in enumerate(COMPONENTS)})
    ds = one_incidence(setup, theta_i_deg, phi_i_deg, lobes, share * R_bins, share, (f_err * psa).sum(axis=(1, 2)),
                       options)
    ds.attrs.update(max_per_axis=int(per_axis), max_bounces=int(max_bounces), triangles_per_cell=0,
                    rays_per_incidence=0, seed=0, wall_s=round(time.perf_counter() - t0, 3), partial=0)
    return ds
