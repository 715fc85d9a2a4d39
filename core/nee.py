"""Single scattering at medium points by next-event estimation: the
in-scattered radiance of the non-delta lights, σ_s / 4π ∫ L_e T dω (isotropic
phase), from light samples and one shadow ray each.

The record estimator takes a record's single-scattering value this way, and
the cache renderer takes it at march points next to a light's surface, where
no cache record may reach (`placement.near_lights`).
"""

from __future__ import annotations

import numpy as np

from .sampling import INV_4PI, pixel_offsets


def single_scattering(lights, caster, geom, x0, rng, samples, which=None):
    """(values (P, 3), shadow rays traced) at points x0 (P, 3): `samples`
    stratified light samples per point (`pixel_offsets`), each light picked
    by the LightSet's selection probabilities among the non-delta lights
    (of the LightSet indices `which`, if given: the lights a cache holds).
    Point and spot lights are left out (their closed forms are added where
    they are needed, `estimator.delta_lights`). No lights: no random numbers
    drawn."""
    x0 = np.asarray(x0, np.float64).reshape(-1, 3)
    P = len(x0)
    sigma_s = np.asarray(geom.sigma_s, np.float64)
    allowed = range(len(lights.lights)) if which is None else set(int(i) for i in which)
    nd = np.array([i for i, l in enumerate(lights.lights) if not l.delta and i in allowed],
                  np.int64)
    if not P or not len(nd) or not (geom.present and sigma_s.max() > 0):
        return np.zeros((P, 3)), 0
    M = int(samples)
    pr = lights.select[nd] / lights.select[nd].sum()
    cdf = np.cumsum(pr)
    p = np.repeat(x0, M, axis=0)
    u = pixel_offsets(rng, np.tile(np.arange(M), P), M)
    j = np.minimum(np.searchsorted(cdf, rng.random(P * M) * cdf[-1], side="right"),
                   len(nd) - 1)
    k = nd[j]
    wi, dist, L, pdf, delta, on_surf, _ = lights.sample(p, np.zeros_like(p), None, u, k=k)
    pdf = pdf / lights.select[k] * pr[j]
    ok = (pdf > 0) & (L.max(axis=1) > 0)
    contrib = np.zeros((P * M, 3))
    m = np.nonzero(ok)[0]
    if len(m):
        tmax = dist[m].copy()
        short = on_surf[m] & np.isfinite(tmax)
        tmax[short] = tmax[short] * (1.0 - 1e-6) - 4.0 * caster.eps
        vis = ~caster.occluded(p[m], wi[m], tmax)
        cv = L[m] / pdf[m][:, None]
        if vis.any():
            v = np.nonzero(vis)[0]
            cv[v] *= geom.transmittance(p[m][v], wi[m][v], tmax[v])
        cv[~vis] = 0.0
        contrib[m] = cv
    return (sigma_s * INV_4PI)[None, :] * contrib.reshape(P, M, 3).mean(axis=1), len(m)
