"""A BRDF file's cells in the tests' statistics (``phi_o_cell_bins``): the bins of a cell share
one value and one error bar, fully correlated, so a statistic over bins counts each cell once,
and a sum over bins adds a cell's errors linearly."""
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
