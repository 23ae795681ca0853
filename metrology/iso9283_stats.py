"""ISO 9283 pose characteristics and their expanded uncertainties (mm, rad; the robot base frame).

Each attained pose j of a commanded pose c is kept as its deviation ``dev_j`` (6,): position ``p_j - p_c`` (mm)
and orientation ``w_j = log(R_j R_c^T)`` (rad), the rotation vector from the commanded to the attained
orientation in the base frame. Its components (a, b, c) are the rotations about the base's X, Y and Z axes that
the standard's a, b, c denote (clause 7.2.1). They relate to the xyz Euler angles of DESIGN.md
(``R = Rx(a) Ry(b) Rz(c)``) by ``w = [e_x, Rx(a) e_y, Rx(a) Ry(b) e_z] (delta a, delta b, delta c)``: equal to
the differences of the Euler angles to first order when the commanded a = b = 0, a mix of them otherwise
(a tool pointing sideways turns "c" into a rotation about a base axis other than Z).

Formulas (n attained poses, bars are means over them; clauses of ISO 9283:1998, not checked against its text,
see :mod:`metrology.iso9283`):

- **pose accuracy** (7.2.1): ``AP_p = |mean(p_j) - p_c|`` with its components ``AP_x, AP_y, AP_z``;
  ``AP_a = mean(a_j) - a_c`` (here the mean of the deviations ``w_a``), ``AP_b``, ``AP_c`` alike;
- **pose repeatability** (7.2.2): ``l_j = |p_j - mean(p)|``, ``RP_l = mean(l) + 3 S_l`` with
  ``S_l = sqrt(sum (l_j - mean(l))^2 / (n - 1))``; ``RP_a = 3 S_a`` (the standard writes +-3 S_a), b, c alike;
- **multi-directional pose accuracy variation** (7.3): the barycentres of the poses reached from each approach
  direction h; ``vAP_p = max_{h,k} |mean_h(p) - mean_k(p)|``, ``vAP_a = max_{h,k} |mean_h(a) - mean_k(a)|``;
- **distance accuracy and repeatability** (7.4), between two poses A and B measured in the same cycles:
  ``D_j = |p_Aj - p_Bj|``, ``D_c = |p_cA - p_cB|``, ``AD_p = mean(D) - D_c``, ``RD_p = 3 S_D``; orientation
  ``D_aj = a_Aj - a_Bj``, ``AD_a = mean(D_a) - (a_cA - a_cB)``, ``RD_a = 3 S_Da``.

**Uncertainty** (k = 2): a parametric bootstrap of the measurement. The attained poses are the measured ones
with their scatter about the barycentre shrunk to what the measurement noise leaves of it, block by block
(position, orientation), a stand-in for the true ones (:func:`_stand_ins`); each draw adds the measurement noise
of every pose (its covariance: the tracker's noise model, or the arc fit's covariance) and one error of the
tracker-to-base relation shared by all (its covariance), and recomputes every characteristic. ``U`` is the
95.45 % quantile of ``|draw - stand-in|``: k = 2 for a Gaussian error, and it covers the bias the noise adds to
the scatter characteristics (RP, vAP, RD), which is reported as ``noise`` (the mean of ``draw - stand-in``): the
measurement noise's own contribution.

That bias depends on the true scatter, which is known only within its own uncertainty, and it is largest, and
changes fastest, where the true scatter is small against the noise (RP of orientation from the arc fit). So the
true scatter is a nuisance parameter, and ``U`` is the largest of the quantiles at two of its values: the
estimate and the lower end of its k = 2 interval (where the bias is largest): the maximum over a confidence set
of the nuisance (R. L. Berger, D. D. Boos, J. Am. Stat. Assoc. 89 (1994) 1012). Taking the estimate alone
under-covers once the noise dominates: the positive part of a noisy "sample covariance less noise" is biased
upwards, hence the bias the noise adds is underestimated (bench/iso9283.py: RP covered 88-91 %).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from metrology.frames import Array, log_so3, skew

COVERAGE = math.erf(2.0 / math.sqrt(2.0))  # 0.9545: k = 2
DRAWS = 2000
NUISANCE_K = 2.0  # the least true scatter the bootstrap is run at: the lower end of its k = 2 interval
ROT = ("a", "b", "c")


def deviations(commanded: Array, positions: Array, rotations: Array | None = None) -> Array:
    """(n, 6) deviations of attained poses from the commanded pose (4x4): mm, then rad (NaN without rotations)."""
    c = np.asarray(commanded, dtype=float)
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    out = np.full((len(p), 6), np.nan)
    out[:, :3] = p - c[:3, 3]
    if rotations is not None:
        r = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
        out[:, 3:] = log_so3(r @ c[:3, :3].T)
    return out


def pose_characteristics(dev: Array) -> dict[str, Array]:
    """AP and RP (clauses 7.2.1, 7.2.2) of deviations (..., n, 6); values (...,) in mm and rad."""
    dev = np.asarray(dev, dtype=float)
    mean = dev.mean(axis=-2)
    out = {"AP_p": np.linalg.norm(mean[..., :3], axis=-1)}
    for i, k in enumerate("xyz"):
        out[f"AP_{k}"] = mean[..., i]
    for i, k in enumerate(ROT):
        out[f"AP_{k}"] = mean[..., 3 + i]
    dist = np.linalg.norm(dev[..., :3] - mean[..., None, :3], axis=-1)
    out["RP_l"] = dist.mean(axis=-1) + 3.0 * dist.std(axis=-1, ddof=1)
    sd = dev[..., 3:].std(axis=-2, ddof=1)
    for i, k in enumerate(ROT):
        out[f"RP_{k}"] = 3.0 * sd[..., i]
    return out


def vap_characteristics(devs: Sequence[Array]) -> dict[str, Array]:
    """vAP (clause 7.3) of the deviations (..., n_h, 6) of one pose reached from each approach direction h."""
    means = np.stack([np.asarray(d, dtype=float).mean(axis=-2) for d in devs], axis=-2)  # (..., H, 6)
    diff = means[..., :, None, :] - means[..., None, :, :]  # (..., H, H, 6)
    out = {"vAP_p": np.linalg.norm(diff[..., :3], axis=-1).max(axis=(-2, -1))}
    for i, k in enumerate(ROT):
        out[f"vAP_{k}"] = np.abs(diff[..., 3 + i]).max(axis=(-2, -1))
    return out


def distance_characteristics(dev_a: Array, dev_b: Array, cmd_a: Array, cmd_b: Array) -> dict[str, Array]:
    """AD and RD (clause 7.4) between poses A and B, measured in the same cycles (deviations (..., n, 6))."""
    dev_a, dev_b = np.asarray(dev_a, dtype=float), np.asarray(dev_b, dtype=float)
    ca, cb = np.asarray(cmd_a, dtype=float)[:3, 3], np.asarray(cmd_b, dtype=float)[:3, 3]
    d = np.linalg.norm((ca + dev_a[..., :3]) - (cb + dev_b[..., :3]), axis=-1)
    out = {"AD_p": d.mean(axis=-1) - float(np.linalg.norm(ca - cb)), "RD_p": 3.0 * d.std(axis=-1, ddof=1)}
    # the commanded orientations' difference drops out of the deviations (both are relative to their own)
    da = dev_a[..., 3:] - dev_b[..., 3:]
    for i, k in enumerate(ROT):
        out[f"AD_{k}"] = da[..., i].mean(axis=-1)
        out[f"RD_{k}"] = 3.0 * da[..., i].std(axis=-1, ddof=1)
    return out


@dataclass(frozen=True)
class PoseSample:
    """The attained poses of one commanded pose (from one approach): deviations (n, 6), their measurement
    covariances (n, 6, 6) in the base frame (mm, rad), and the commanded pose (4x4)."""

    commanded: Array
    dev: Array
    cov: Array


@dataclass(frozen=True)
class Estimate:
    value: float
    U: float  # expanded uncertainty, k = 2
    noise: float  # mean shift the measurement noise adds (the bias of the scatter characteristics)

    def as_dict(self, scale: float = 1.0) -> dict[str, float | None]:
        def f(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v) * scale

        return {"value": f(self.value), "U": f(self.U), "noise": f(self.noise)}


def _sym_root(m: Array, inverse: bool = False) -> Array:
    """Symmetric square root (or its pseudo-inverse) of symmetric positive semi-definite matrices (..., k, k)."""
    w, v = np.linalg.eigh(m)
    w = np.clip(w, 0.0, None)
    if inverse:
        top = w.max(axis=-1, keepdims=True)
        r = np.where(w > 1e-12 * np.maximum(top, 1e-300), 1.0 / np.sqrt(np.where(w > 0, w, 1.0)), 0.0)
    else:
        r = np.sqrt(w)
    return (v * r[..., None, :]) @ np.swapaxes(v, -1, -2)


def _stand_ins(dev: Array, cov: Array, k: float) -> Array:
    """(n, 6) stand-ins for the true deviations: their scatter about the mean carried, block by block (position,
    orientation), from the sample covariance ``s`` to an estimate of the true poses' own scatter.

    In coordinates whitened by the mean noise covariance ``C`` (noise covariance I), take the eigenvalues ``mu``
    of ``s``. Given the true poses, the sample variance along a direction is the true one ``lam`` plus twice the
    cross term plus the noise's: mean ``lam + 1``, variance ``(4 lam + 2) / (n - 1)`` (the cross term's
    ``4 lam / (n - 1)``, the noise's ``2 / (n - 1)``; the true poses are the measurand, so their own sampling
    spread does not enter). The true scatter along that direction is taken as
    ``max(0, mu - 1 - k sqrt((4 max(mu - 1, 0) + 2) / (n - 1)))``: ``k = 0`` the estimate, ``k = 2`` the lower
    end of its k = 2 interval."""
    n = len(dev)
    mean = dev.mean(axis=0)
    x = dev - mean
    out = np.array(dev, dtype=float)
    if n < 2:
        return out
    for block in (slice(0, 3), slice(3, 6)):
        xb = x[:, block]
        if not np.all(np.isfinite(xb)):
            continue
        s = xb.T @ xb / (n - 1)
        noise = np.nan_to_num(cov[:, block, block]).mean(axis=0)
        if not np.any(noise):
            continue
        root, inv_root = _sym_root(noise), _sym_root(noise, inverse=True)
        mu, v = np.linalg.eigh(inv_root @ s @ inv_root)
        lam = mu - 1.0
        lam = np.clip(lam - k * np.sqrt((4.0 * np.clip(lam, 0.0, None) + 2.0) / (n - 1)), 0.0, None)
        target = root @ ((v * lam) @ v.T) @ root
        a = _sym_root(s, inverse=True) @ _sym_root(target)
        out[:, block] = mean[block] + xb @ a
    return out


def _draw_noise(cov: Array, rng: np.random.Generator, draws: int) -> Array:
    """(draws, n, 6) Gaussian draws of per-pose covariances (n, 6, 6); rotation NaN rows stay 0."""
    c = np.nan_to_num(np.asarray(cov, dtype=float))
    w, v = np.linalg.eigh(c)
    root = v * np.sqrt(np.clip(w, 0.0, None))[:, None, :]
    z = rng.standard_normal((draws, c.shape[0], 6))
    return np.einsum("nij,dnj->dni", root, z)


def _base_shift(positions: Array, e: Array) -> Array:
    """(draws, n, 6) deviations that errors ``e`` (draws, 6) of the tracker-to-base relation add: a translation t
    and a small rotation w (base frame) move each pose at ``positions`` (n, 3) by ``t + w x p`` and turn it by w."""
    lin = e[:, None, :3] - np.einsum("nij,dj->dni", skew(positions), e[:, 3:])
    return np.concatenate([lin, np.broadcast_to(e[:, None, 3:], lin.shape)], axis=-1)


def estimate(
    fn: Callable[[list[Array]], dict[str, Array]],
    samples: Sequence[PoseSample],
    base_cov: Array | None,
    rng: np.random.Generator,
    draws: int = DRAWS,
) -> dict[str, Estimate]:
    """Every characteristic ``fn`` computes from the samples' deviations, with its expanded uncertainty
    (see the module docstring). ``fn`` takes one array (..., n_i, 6) per sample."""
    value = fn([s.dev for s in samples])
    base_rng, noise_rng = rng.spawn(2)
    e = np.zeros((draws, 6))
    if base_cov is not None:  # one error of the relation per draw, shared by every sample
        w, v = np.linalg.eigh(np.asarray(base_cov, dtype=float))
        e = base_rng.standard_normal((draws, 6)) @ (v * np.sqrt(np.clip(w, 0.0, None))).T
    shifts = [_draw_noise(s.cov, noise_rng, draws) + _base_shift(s.commanded[:3, 3] + s.dev[:, :3], e) for s in samples]
    diffs = []  # per characteristic, the draws' errors at the estimated and at the least true scatter
    for k_scatter in (0.0, NUISANCE_K):
        truth = [_stand_ins(s.dev, s.cov, k_scatter) for s in samples]
        ref = fn(truth)
        rep = fn([t + d for t, d in zip(truth, shifts, strict=True)])
        diffs.append({k: np.asarray(rep[k]) - np.asarray(ref[k]) for k in value})
    out = {}
    for k, v in value.items():
        fins = [d[k][np.isfinite(d[k])] for d in diffs]
        if not math.isfinite(float(v)) or not all(f.size for f in fins):
            out[k] = Estimate(float(v), math.nan, math.nan)
            continue
        u = max(float(np.quantile(np.abs(f), COVERAGE)) for f in fins)
        out[k] = Estimate(float(v), u, float(fins[0].mean()))
    return out


__all__ = [
    "COVERAGE",
    "Estimate",
    "PoseSample",
    "deviations",
    "distance_characteristics",
    "estimate",
    "pose_characteristics",
    "vap_characteristics",
]
