"""Rectified flow, independent of any network (paper Sec. "Diffusion Pipeline").

Convention everywhere: Z_t = (1 - t) Z + t eps, t = 1 is noise, t = 0 is data, and the
network predicts the velocity v = Z - eps (so dZ_t/dt = -v).

    timesteps.py  training t ~ logit-tan (paper) | uniform | logit-normal
    path.py       interpolate / velocity_target / masked flow_loss
    cfg.py        CFG dropout to the null text condition, guided velocity (one batched call)
    solvers.py    ODE samplers from t = 1 to t = 0 (euler, midpoint, heun), seeded noise
"""

from .cfg import cfg_dropout, guided_velocity, pad_text
from .path import flow_loss, interpolate, latent_mask, velocity_target
from .solvers import SOLVERS, sample_noise, sample_ode, time_grid
from .timesteps import SCHEDULES, logit_tan_cdf, sample_timesteps

__all__ = [
    "cfg_dropout", "guided_velocity", "pad_text",
    "flow_loss", "interpolate", "latent_mask", "velocity_target",
    "SOLVERS", "sample_noise", "sample_ode", "time_grid",
    "SCHEDULES", "logit_tan_cdf", "sample_timesteps",
]
