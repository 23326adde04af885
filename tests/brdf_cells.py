"""A BRDF file's cells in the tests' statistics (``phi_o_cell_bins``): the bins of a cell share
one value and one error bar, fully correlated, so a statistic over bins counts each cell once,
and a sum over bins adds a cell's errors linearly. Also :func:`remapped`: one incidence's bins
moved onto the grid of the incidence its lattice symmetry folds it to."""
import numpy as np


def one_per_cell(cells, n_phi: int) -> np.ndarray:
    """(n_t, n_p) True on the first azimuth bin of each cell of each row."""
    return (np.arange(n_phi)[None, :] % np.asarray(cells)[:, None]) == 0


def summed_error(err_psa, cells) -> np.ndarray:
    """The standard error of a sum over every outgoing bin of ``err_psa`` (..., n_t, n_p), each
    bin's error times its projected solid angle: cells independent, bins within one not."""
    cells = np.asarray(cells)
    per_cell = np.where(one_per_cell(cells, err_psa.shape[-1]), err_psa * cells[:, None], 0.0)
    return np.sqrt((per_cell ** 2).sum(axis=(-2, -1)))


def remapped(ds_ref, ds, phi_i, sector_deg: float = 90.0):
    """(brdf, brdf_stderr) (n_wl, n_t, n_p) of ``ds`` (one incidence at azimuth ``phi_i``) on the
    outgoing grid of ``ds_ref``, the folded incidence's: each outgoing bin moved by the lattice
    symmetry's operation that folds phi_i (``sector_deg``: 90 for C4v, 60 for C6v)."""
    from calidea_mi.multiscale.symmetry import apply_fold, fold_azimuth
    _, sign, shift = fold_azimuth(phi_i, sector_deg=sector_deg)
    target = apply_fold(ds.phi_o_deg.values, sign, shift)                # g(phi_o) for each bin of ds
    order = np.searchsorted(ds_ref.phi_o_edge_deg.values, target, side="right") - 1
    out = np.empty_like(ds.brdf.values[0, 0])
    err = np.empty_like(out)
    out[..., order] = ds.brdf.values[0, 0]
    err[..., order] = ds.brdf_stderr.values[0, 0]
    return out, err
