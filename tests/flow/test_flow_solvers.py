"""ODE samplers against an exact velocity oracle.

Data Z ~ N(mu, s^2 I) and eps ~ N(0, I): the exact rectified-flow velocity is linear in x,
    v(x, t) = mu - (t - (1 - t) s^2) / sigma_t^2 * (x - (1 - t) mu),  sigma_t^2 = (1 - t)^2 s^2 + t^2,
and the ODE carries the noise eps at t = 1 to the data point mu + s eps at t = 0 (the affine map
between the Gaussian marginals). Its paths are curved in t, so the samplers' orders show.
"""

import pytest
import torch

from amm_lightning.flow import sample_noise, sample_ode

S = 0.5


def _oracle(mu):
    def v(x, t):
        t = t.double().view(-1, *([1] * (x.dim() - 1)))
        sig2 = (1 - t) ** 2 * S ** 2 + t ** 2
        return (mu - (t - (1 - t) * S ** 2) / sig2 * (x.double() - (1 - t) * mu)).float()
    return v


def _setup(chunks=2):
    mu = sample_noise((2, chunks, 5, 32), seed=1).double()
    eps = sample_noise((2, chunks, 5, 32), seed=2)
    return mu, eps, (mu + S * eps.double()).float()


@pytest.mark.parametrize("method", ["euler", "midpoint", "heun"])
def test_each_sampler_reaches_data_point(method):
    mu, eps, exact = _setup()
    x0 = sample_ode(_oracle(mu), eps, steps=64, method=method)
    err = (x0 - exact).abs().max().item()
    tol = {"euler": 0.06, "midpoint": 1e-3, "heun": 1e-3}[method]  # first vs second order at 64 steps
    assert err < tol, (method, err)
    # the sign convention matters: far from the noise, near the data
    assert (x0 - exact).norm() < 0.02 * (eps - exact).norm()


def test_heun_and_midpoint_beat_euler_at_equal_steps():
    mu, eps, exact = _setup()
    errs = {m: (sample_ode(_oracle(mu), eps, steps=16, method=m) - exact).abs().max().item()
            for m in ("euler", "midpoint", "heun")}
    assert errs["heun"] < 0.05 * errs["euler"], errs
    assert errs["midpoint"] < 0.05 * errs["euler"], errs
    # Euler is first order: doubling the steps about halves its error
    e32 = (sample_ode(_oracle(mu), eps, steps=32, method="euler") - exact).abs().max().item()
    assert 0.35 < e32 / errs["euler"] < 0.65


def test_time_grid_direction_and_any_chunk_count():
    seen = []
    def v(x, t):
        seen.append(t[0].item())
        assert t.shape == (x.shape[0],) and t.dtype == torch.float32
        return torch.zeros_like(x)
    noise = sample_noise((1, 3, 4, 32), seed=0)  # 3 chunks = 48 frames
    out = sample_ode(v, noise, steps=4)
    assert torch.equal(out, noise) and seen == [1.0, 0.75, 0.5, 0.25]
    with pytest.raises(ValueError, match="heun"):
        sample_ode(v, noise, method="rk4")


def test_seeded_noise_reproducible():
    a, b = sample_noise((2, 3), seed=7), sample_noise((2, 3), seed=7)
    assert torch.equal(a, b) and not torch.equal(a, sample_noise((2, 3), seed=8))
    assert sample_noise((2, 3), seed=7, dtype=torch.bfloat16).dtype == torch.bfloat16
