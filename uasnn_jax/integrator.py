"""Classical fixed-step Runge–Kutta 4 (SPEC §8)."""

from __future__ import annotations


def rk4_step(f, t, x, dt):
    """One RK4 step of ẋ = f(t, x); ``f`` returns (ẋ, aux). Returns (x(t + dt), aux at (t, x))."""
    k1, aux = f(t, x)
    k2, _ = f(t + 0.5 * dt, x + 0.5 * dt * k1)
    k3, _ = f(t + 0.5 * dt, x + 0.5 * dt * k2)
    k4, _ = f(t + dt, x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), aux
