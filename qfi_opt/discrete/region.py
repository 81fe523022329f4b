"""Where the actuator limits are never reached: :func:`input_region` for continuous-time and
sampled certificates.

The law is u = K x + Kw w_hat = [K, Kw] z + Kw w (z = [x; e], e = w_hat - w, eq. (4)): the
input depends on w itself, not only on z, so a limit |u_i| <= u_max_i leaves
u_max_i - ||Kw_i|| w_max for the part [K, Kw]_i z once ||w|| <= w_max is assumed. On an
invariant ellipsoid of the certificate that part is at most level * (a proven bound), which gives
the largest level at which no limit is reached (see :class:`~qfi_opt.discrete.InputRegion`).

* Continuous time (:class:`qfi_opt.Certificate`, its invariant ellipsoid z'Q^-1 z <= level^2 of
  (15), invariant for every level >= alpha): with exact matching
  u' = K x' + Kw w_hat' = [K (A + B K), K B Kw - Kw L Bw] z (w_hat' = -L Bw e by eqs. (2)
  and (5): the rate does not involve w' at all), so the rate limits are bounds on a linear
  function of z too. The float residual B Kw + Bw (the certificate's ``residual_gain``) is not
  included (the region is stated up to it).
* Sampled (:class:`~qfi_opt.discrete.DiscreteCertificate`): at every sample, with the rate
  limit on u[k+1] - u[k] (see :mod:`qfi_opt.discrete.certificate`); everything proven,
  including the residual.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ..arguments import checked, real
from ..certify import Certificate
from ..errors import InputError
from ..limits import Limits
from ..verify import UP, Enclosure, exact, max_eig_upper
from .certificate import (
    Cap,
    DiscreteCertificate,
    InputRegion,
    _cap,
    _sampled_region,
    check_alpha,
    region_from_caps,
    row_norms,
)
from .loop import block, loop_gains, rows

__all__ = ["input_region"]


def _row_level(r: Enclosure, Q: np.ndarray) -> float:
    """A proven upper bound on sqrt(r Q r') for every row r of the (1, k) enclosure:
    ||Q^{1/2} r'|| <= sqrt(mid Q mid') + sqrt(lambda_max(Q)) ||rad||."""
    e = exact(r.mid) @ exact(Q) @ exact(r.mid.T)
    quad = max(float(e.mid[0, 0] + e.rad[0, 0]), 0.0) * UP
    spread = math.sqrt(max(float(max_eig_upper(Q)), 0.0)) * float(np.linalg.norm(r.rad))
    return (math.sqrt(quad) + spread) * UP


def _continuous(c: Certificate, lim: Limits, w_max: float) -> InputRegion:
    if c.ellipsoid_Q is None:
        raise InputError(
            "the certificate has no verified invariant ellipsoid (certify(..., ellipsoid=True)); "
            "no input region can be stated"
        )
    d = c.design
    p = d.plant
    Q = c.ellipsoid_Q
    K, Kw = exact(d.K), exact(d.Kw)
    g = block([[K, Kw]])
    rate = block(
        [[K @ (exact(p.A) + exact(p.B) @ K), K @ exact(p.B) @ Kw - Kw @ exact(d.L) @ exact(p.Bw)]]
    )
    kw = row_norms(Kw)
    caps: list[Cap] = []
    if lim.u_max is not None:
        for i in map(int, np.flatnonzero(np.isfinite(lim.u_max))):
            s = _row_level(rows(g, i, i + 1), Q)
            cap = _cap(float(lim.u_max[i]), float(kw[i]) * w_max, s)
            caps.append((cap, 0.0, f"|u{i + 1}| <= {lim.u_max[i]:g}"))
    if lim.rate_max is not None:
        for i in map(int, np.flatnonzero(np.isfinite(lim.rate_max))):
            t = _row_level(rows(rate, i, i + 1), Q)
            cap = _cap(float(lim.rate_max[i]), 0.0, t)
            caps.append((cap, 0.0, f"|du{i + 1}/dt| <= {lim.rate_max[i]:g}"))
    note = (
        f"up to the float matching residual (residual_gain {c.residual_gain:.3g} times sup||w|| "
        f"in x), which the continuous-time ellipsoid does not include"
        if c.residual_gain > 0
        else ""
    )
    return region_from_caps(
        "z'Q^-1 z <= level^2, z = [x; e]", Q, True, lambda a: a, c.alpha, w_max, caps, note
    )


@checked(w_max=real)
def input_region(certificate: Any, limits: Limits, *, w_max: float) -> InputRegion:
    """The region where the limits are never reached, for a certificate and ||w|| <= w_max.

    Parameters
    ----------
    certificate : Certificate or DiscreteCertificate
    limits : Limits
    w_max : float
        Bound on ||w(t)|| for all t (the law's compensation Kw w uses part of each limit).
    """
    if not isinstance(limits, Limits):
        raise InputError(f"limits must be a qfi_opt.Limits; got {type(limits).__name__}")
    _, w = check_alpha(0.0, w_max)
    assert w is not None
    if isinstance(certificate, Certificate):
        return _continuous(certificate, limits.checked(certificate.design.plant.m), w)
    if isinstance(certificate, DiscreteCertificate):
        dd = dataclasses.replace(
            certificate.discrete, limits=limits.checked(certificate.discrete.m)
        )
        out = _sampled_region(dd, loop_gains(dd), certificate.alpha, w)
        if out is None:
            raise InputError(
                "the sampled loop has no verified invariant ellipsoid; no input region can be stated"
            )
        return out
    raise InputError(
        f"input_region needs a Certificate or a DiscreteCertificate; got {type(certificate).__name__}"
    )
