"""Law configurations that exercise every branch of the board's law; random inputs from
orchestrator.hil.backtoback."""
from __future__ import annotations

from hardware.lawspec import LawConfig, LawLayout, default_config
from orchestrator.hil.backtoback import random_inputs  # noqa: F401 (the tests' inputs)

LAWS = ("funnel", "distributed", "wave", "track")

#: scenario A's structure: S(5,6), every cell present, 20 objects, metres
A_LAYOUT = LawLayout(5, 6, tuple(tuple([True] * 6) for _ in range(5)), 20, "m")

_TRACK_T = dict(Kx=0.5, Ky=0.5, Mx=100.0, My=100.0, Dx=0.3, Dy=0.3, Fx=0.5, Fy=0.4, band=90.0,
                mu_s=0.08, mu_k=0.06, boost=100.0, boost_rate=0.3, boost_from=500.0, edge_gain=2.0)
_TRACK_A = dict(Kx=0.3, Ky=0.3, Mx=1.0, My=1.0, Dx=0.8, Dy=0.8, Fx=0.5, Fy=0.5, band=0.75, mu_s=0.01,
                mu_k=0.01, boost=0.6, boost_rate=0.25, boost_from=4.0, edge_gain=2.0)


def t_config(law: str, shape: int = 0, lag: bool = False, exit_side: int | None = None, **extra) -> LawConfig:
    """The prototype T (mm, one object): its exit (W) unless ``exit_side`` says otherwise; with
    ``lag`` the controller's actuator model is the L12-I's (0.2 s, 23 mm/s)."""
    base = default_config()
    kw = dict(_TRACK_T, exit_tilt=0.3, predict=0.3)
    if lag:
        kw.update(tau=0.2, v_max=23.0)
    kw.update(extra)
    cfg = base.replace(law=law, shape=shape, **kw)
    return cfg if exit_side is None else cfg.replace(exit_side=exit_side)


def a_config(law: str, shape: int = 1, exit_side: int = 0, **extra) -> LawConfig:
    """Scenario A's grid in SI (W = L = 2 m, l = 1 m), reference C(3,1), lag 0.2 s, 0.23 m/s."""
    p = dict(default_config().params, W=2.0, L=2.0, stroke=1.0, xr=5.0, yr=1.0, z_start=0.0, tau=0.2,
             v_max=0.23, exit_tilt=0.2, predict=0.5, **_TRACK_A)
    p.update(extra)
    return LawConfig(A_LAYOUT, law, 3, 1, exit_side, shape, p)
