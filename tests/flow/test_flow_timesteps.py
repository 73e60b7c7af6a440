"""Training timestep schedules: the logit-tan draw follows the paper's formula (KS test)."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from amm_lightning.flow import logit_tan_cdf, sample_timesteps


def test_logit_tan_matches_formula_distribution():
    g = torch.Generator().manual_seed(0)
    t = sample_timesteps(20000, "logit_tan", generator=g).numpy()
    assert t.min() >= 0 and t.max() <= 1
    res = stats.kstest(t, logit_tan_cdf)
    assert res.pvalue > 0.01, res
    # and it is not simply uniform: the density peaks at 0.5
    assert stats.kstest(t, "uniform").pvalue < 1e-6


def test_logit_tan_density_is_not_zero_at_the_ends():
    """Unlike the logit-normal, logit-tan keeps density 2 / pi (0.64) at t = 0 and 1 and peaks
    at 4 / pi in the middle (the module docstring's figures)."""
    g = torch.Generator().manual_seed(2)
    t = sample_timesteps(400_000, "logit_tan", generator=g).numpy()
    dens, _ = np.histogram(t, bins=50, range=(0, 1), density=True)
    assert dens[0] == pytest.approx(2 / math.pi, rel=0.05) and dens[-1] == pytest.approx(2 / math.pi, rel=0.05)
    assert dens[24:26].mean() == pytest.approx(4 / math.pi, rel=0.05)
    ln = sample_timesteps(400_000, "logit_normal", generator=g).numpy()
    assert np.histogram(ln, bins=50, range=(0, 1), density=True)[0][[0, -1]].max() < 0.05


def test_logit_tan_equals_paper_expression_for_same_u():
    # t = 1 - 1 / (tan(pi u / 2) + 1) evaluated literally on the same uniform draws
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    t = sample_timesteps(1000, "logit_tan", generator=g1).double()
    u = torch.rand(1000, generator=g2).double()
    literal = 1 - 1 / (torch.tan(math.pi * u / 2) + 1)
    torch.testing.assert_close(t, literal, atol=1e-5, rtol=0)


@pytest.mark.parametrize("schedule,cdf", [("uniform", "uniform"),
                                          ("logit_normal", lambda x: stats.norm.cdf(np.log(x / (1 - x))))])
def test_other_schedules(schedule, cdf):
    t = sample_timesteps(5000, schedule, generator=torch.Generator().manual_seed(1)).numpy()
    assert stats.kstest(t, cdf).pvalue > 0.01


def test_seeded_and_bad_name():
    a = sample_timesteps(8, generator=torch.Generator().manual_seed(5))
    b = sample_timesteps(8, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and a.shape == (8,) and a.dtype == torch.float32
    with pytest.raises(ValueError, match="logit_tan"):
        sample_timesteps(4, "cosine")
