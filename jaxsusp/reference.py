"""An independent reference: the plant of (1)–(4) written out in plain numpy for scipy.

Deliberately shares no code with the JAX simulator (not even :mod:`jaxsusp.model`): the
equations are typed again from the paper so that a mistake in one is caught by the other.
Integrated by ``scipy.integrate.solve_ivp`` with an explicit high-order method (DOP853) at
tight tolerance; LSODA stalls at the membership switch x6 = 0.  Slow by design: one run at a time.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp


def _road(road, t):
    amp, freq, phase = (np.asarray(v, dtype=float) for v in (road.amp, road.freq, road.phase))
    arg = 2 * math.pi * freq * t + phase
    zr = float(np.sum(amp * (np.sin(arg) - np.sin(phase))))
    w = float(np.sum(amp * 2 * math.pi * freq * np.cos(arg)))
    H, T, t0 = float(road.bump_height), float(road.bump_duration), float(road.bump_start)
    s = (t - t0) / T
    if 0.0 <= s <= 1.0:
        zr += 0.5 * H * (1 - math.cos(2 * math.pi * s))
        w += 0.5 * H * 2 * math.pi / T * math.sin(2 * math.pi * s)
    return zr, w


def _plant(p):
    return {k: float(getattr(p, k)) for k in p.names}


def reference_simulate(p, controller: str, K, road, duration=5.0, dt=1e-3, rtol=1e-10, atol=1e-12,
                       method="DOP853", max_step=np.inf):
    """Metrics dict (a subset of docs/metrics.md) and the sampled states, by solve_ivp.

    ``controller``: ``passive``, ``skyhook`` or ``fuzzy`` (``K`` of shape (2, 6)).
    Samples on t_k = k·dt, k = 1…n, as the JAX simulator does.
    """
    q = _plant(p)
    K = None if K is None else np.asarray(K, dtype=float)
    ms, mu, cs, ks, kt, ct = q["ms"], q["mu"], q["cs"], q["ks"], q["kt"], q["ct"]

    def fval(x5, x6):
        return math.sqrt(max(q["Ps"] - np.sign(x6) * x5 / q["As"], 0.0))

    def voltage(x):
        f = fval(x[4], x[5])
        h1 = min(max((q["fmax"] - f) / (q["fmax"] - q["fmin"]), 0.0), 1.0)
        return float((h1 * K[0] + (1 - h1) * K[1]) @ x)

    def force(x):
        if controller == "passive":
            return 0.0
        if controller == "skyhook":
            return -q["csky"] * x[2]
        return x[4]

    def rhs(t, x):
        w = _road(road, t)[1]
        F = force(x)
        fs = ks * x[0] + cs * (x[2] - x[3])
        dx = np.zeros(6)
        dx[0] = x[2] - x[3]
        dx[1] = x[3] - w
        dx[2] = (-fs + F) / ms
        dx[3] = (fs - kt * x[1] - ct * (x[3] - w) - F) / mu
        if controller == "fuzzy":
            u = min(max(voltage(x), -q["ulim"]), q["ulim"])
            dx[4] = (-q["beta"] * x[4] - q["alpha"] * q["As"] ** 2 * (x[2] - x[3])
                     + q["gam"] * q["As"] * fval(x[4], x[5]) * x[5])
            dx[5] = (-x[5] + q["Kc"] * u) / q["tau"]
        return dx

    n = int(round(duration / dt))
    t_eval = dt * np.arange(1, n + 1)
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), np.zeros(6), method=method, t_eval=t_eval,
                    rtol=rtol, atol=atol, max_step=max_step)
    X = sol.y.T
    accel, zs, F, u = [], [], [], []
    for t, x in zip(sol.t, X):
        Fx = force(x)
        accel.append((-ks * x[0] - cs * (x[2] - x[3]) + Fx) / ms)
        zs.append(x[0] + x[1] + _road(road, t)[0])
        F.append(Fx)
        u.append(voltage(x) if controller == "fuzzy" else 0.0)
    accel, zs, F, u = map(np.asarray, (accel, zs, F, u))
    metrics = {
        "rms_accel": float(np.sqrt(np.mean(accel**2))),
        "peak_accel": float(np.max(np.abs(accel))),
        "rms_zs": float(np.sqrt(np.mean(zs**2))),
        "max_deflection": float(np.max(np.abs(X[:, 0]))),
        "rms_tyre_load": float(np.sqrt(np.mean((kt * X[:, 1]) ** 2))),
        "max_force": float(np.max(np.abs(F))),
        "max_voltage": float(np.max(np.abs(u))),
        "saturation_fraction": float(np.mean(np.abs(u) > q["ulim"])),
        "success": bool(sol.success) and sol.t.size == n,
        "nfev": int(sol.nfev),
    }
    return metrics, X
