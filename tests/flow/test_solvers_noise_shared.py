"""The flow's prior with a shared part (flow/solvers.py: sample_noise(shared=...), mix_shared)."""

import pytest
import torch

from amm_lightning.flow import mix_shared, sample_noise


def test_shared_zero_draws_the_same_numbers_as_before():
    a = sample_noise((3, 2, 5, 4), seed=7)
    b = sample_noise((3, 2, 5, 4), seed=7, shared=0.0)
    assert torch.equal(a, b)


def test_shared_noise_is_unit_normal_with_that_correlation_across_tokens():
    # many samples: per-entry variance 1, correlation between two tokens of a sample = shared,
    # between two channels of one token 0, between two samples 0
    rho = 0.4
    x = sample_noise((20000, 2, 3, 2), seed=0, shared=rho)
    assert abs(float(x.var()) - 1.0) < 0.03 and abs(float(x.mean())) < 0.02
    tok = torch.corrcoef(torch.stack([x[:, 0, 0, 0], x[:, 1, 2, 0]]))[0, 1]
    ch = torch.corrcoef(torch.stack([x[:, 0, 0, 0], x[:, 0, 0, 1]]))[0, 1]
    assert abs(float(tok) - rho) < 0.03 and abs(float(ch)) < 0.03
    assert abs(float(torch.corrcoef(torch.stack([x[:-1, 0, 0, 0], x[1:, 0, 0, 0]]))[0, 1])) < 0.03


def test_mix_shared_formula_and_range():
    eps, common = torch.randn(2, 3, 4, 5), torch.randn(2, 1, 1, 5)
    torch.testing.assert_close(mix_shared(eps, common, 0.25), 0.75 ** 0.5 * eps + 0.5 * common)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="shared"):
            mix_shared(eps, common, bad)
