"""The tests' bound on the pooled z statistic (/tests/student_t.py) against closed forms."""
from scipy import stats

from student_t import mean_t_squared_bound


def test_with_many_degrees_of_freedom_the_bound_is_the_chi_squared_quantile():
    """t^2 tends to chi^2 with 1 degree of freedom, so the mean of n of them to chi^2_n / n."""
    for n in (4, 20):
        exact = stats.chi2.ppf(1 - 1e-3, n) / n
        assert abs(mean_t_squared_bound(n, 100_000, 1e-3) - exact) < 0.03 * exact


def test_few_degrees_of_freedom_have_the_heavier_tail():
    """At 15 degrees of freedom the 1e-4 bound of 14 bins is well above E + 4 sd (3.12), which
    the mean exceeds with probability 3e-3: the tail of t^2 is not Gaussian."""
    nu, n = 15, 14
    var = 2 * nu ** 2 * (nu - 1) / ((nu - 2) ** 2 * (nu - 4))
    assert mean_t_squared_bound(n, nu) > nu / (nu - 2) + 4 * (var / n) ** 0.5 + 1.0
    assert mean_t_squared_bound(n, nu) > mean_t_squared_bound(4 * n, nu)
