"""A synthetic RadarScenes: simulated drives written in the data set's format.

``generate(out_dir, sequences=12, seed=0)`` writes a complete tree::

    <out_dir>/data/sequences.json, sensors.json
    <out_dir>/data/sequence_<k>/radar_data.h5, scenes.json
    <out_dir>/data/sequence_<k>/camera/<timestamp>.jpg         (placeholders, one per 4 scans)

that :class:`grt.data.RadarScenes`, the official ``radar_scenes`` package (its
``Sequence`` and viewer) or any reader of the real files reads (``docs/data.md``).
Command line: ``grt synth --out DIR [--sequences N] [--seed S] [--plot]`` or
``python -m grt.data.synthetic --out DIR ...``.

What is simulated, per sequence (deterministic per ``seed``):

* a road (straights and curves; 1 or 2 lanes per direction) and an ego car
  driving on the right lane with a speed controller, standing at a junction
  in some sequences (odometry at 100 Hz: pose, ``vx``, ``yaw_rate``);
* four radars at the real mountings (``sensors.json``), +-60 deg field of view,
  100 m range, firing in a fixed, per-sequence order about 15 ms apart in a
  ~74 ms cycle; about 3 % of the cycles miss one sensor;
* a static world in road coordinates: building facades (with corners and side
  walls), guard rails, curbs, parked cars, poles, trees and ground clutter.
  Each static scatterer is detected with a Swerling-1 probability from its
  SNR (RCS, ``r**-4``, antenna gain, incidence angle); detections in the same
  (range, Doppler) resolution cell merge into the strongest one, and an
  adaptive threshold keeps the strongest ``100 (n / 100) ** 0.7`` of a scan's
  ``n > 100`` (:func:`_cfar_budget`).  While the ego car stands, every static
  return has zero Doppler and many share cells, so standing scans hold fewer
  detections -- the effect seen in the real data;
* occlusion: per scan, an azimuth buffer (0.5 deg bins) of the nearest solid
  surface (facades, parked and moving vehicles) hides, with probability
  0.85, whatever lies more than 1 m behind it -- static and moving alike;
* moving road users with real extents, speeds and trajectories: a car (or
  bus) ahead that the ego car follows, oncoming cars and large vehicles,
  overtaking traffic in a second lane, cyclists and motorbikes, pedestrians and
  pedestrian groups on the sidewalks, pedestrians crossing in front of a
  standing ego car and cross traffic at its junction, rare dogs (``animal``)
  and other objects.  Detections lie on the sides of the object's box that
  face the sensor; their number per scan follows a count-vs-range curve per
  class (``_COUNT_CURVE``, set so that the realism report matches the real
  data: cars ~12 at 1 m, ~2 at 40 m);
* measurements: range (sigma 4 cm) and azimuth noise, RCS by class and
  distance, raw radial velocity ``vr`` from the true relative motion of target
  and sensor (so crossing objects show little Doppler) plus noise,
  ``vr_compensated`` from ``vr`` with the odometry (exactly the formula of
  ``docs/data.md``);
* the radar effects of :class:`Effects`, each switchable, all on by default:
  multipath ghosts and clutter (labelled static), micro-Doppler, azimuth
  noise growing towards the edge of the field of view, missed detections;
* frames: ``x_cc, y_cc`` from the measured range/azimuth and the mounting;
  ``x_seq, y_seq`` with the ego pose at the scan time; scans before the first
  odometry row have NaN ``x_seq, y_seq, vr_compensated`` (as at the ends of
  real sequences).

Choices for learnability (stated, within plausible statistics): sequences are
short (20-30 s, drawn per sequence) and traffic is kept near the ego car (a
followed vehicle in 55 % of the sequences, oncoming traffic every ~6-9 s per
lane, sidewalk pedestrians around the ego car's path).  Scenarios rotate
through urban (1 or 2 lanes, facades, parked cars), junction (the ego car
stands 35-60 % of the time; crossing pedestrians and cross traffic) and
arterial (guard rails, faster traffic).  How each statistic compares with the
real data: ``benchmarks/synthetic_realism.py`` and ``docs/data.md``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .._args import int_in
from .._io import atomic_path, atomic_write_text
from .labels import DEFAULT_MOUNTINGS, VAL_SEQUENCES

__all__ = ["generate", "Effects", "EFFECTS", "add_arguments", "add_effect_arguments", "effects_from_args", "run",
           "sequence_plan", "RADAR_DTYPE", "ODOMETRY_DTYPE"]

#: compound row of ``radar_data`` as the real files store it
RADAR_DTYPE = np.dtype([
    ("timestamp", "<u8"), ("sensor_id", "u1"), ("range_sc", "<f4"), ("azimuth_sc", "<f4"),
    ("rcs", "<f4"), ("vr", "<f4"), ("vr_compensated", "<f4"), ("x_cc", "<f4"), ("y_cc", "<f4"),
    ("x_seq", "<f4"), ("y_seq", "<f4"), ("uuid", "S36"), ("track_id", "S36"), ("label_id", "u1"),
])
ODOMETRY_DTYPE = np.dtype([
    ("timestamp", "<u8"), ("x_seq", "<f8"), ("y_seq", "<f8"), ("yaw_seq", "<f8"),
    ("vx", "<f8"), ("yaw_rate", "<f8"),
])

FOV = np.deg2rad(60.0)
MAX_RANGE = 100.0
CYCLE_S = 0.074
SCAN_GAP_S = 0.015
ODO_DT = 0.01
LANE = 3.5
SCANS_PER_IMAGE = 4
_OCC_BIN = np.deg2rad(0.5)
_CFAR_N0, _CFAR_ALPHA = 100, 0.3  # adaptive threshold of the static detections (_cfar_budget)
_TPL = 128  # scatterers on the perimeter of each moving object's box
_SOLID_KINDS = (1, 7, 8)  # static scatterer kinds that hide what is behind: parked cars, facades, corners
_SCENARIOS = ("urban", "junction", "arterial", "urban", "junction")
# raw label ids
CAR, LARGE, TRUCK, BUS, TRAIN, BICYCLE, MOTO, PED, GROUP, ANIMAL, OTHER, STATIC = range(12)
_SOLID_LABELS = (CAR, LARGE, TRUCK, BUS, TRAIN)  # moving objects that hide what is behind them

# detections per object per scan: n(r) = a * max(r, 1) ** -b at the mean range r of its visible
# scatterers, times the square root of their share of the facing ones (set by the realism report,
# benchmarks/synthetic_realism.py); for a pedestrian group
# it is per member, decaying faster: far away the sensor no longer resolves the members
_COUNT_CURVE = {CAR: (30.0, 0.74), LARGE: (72.0, 0.9), TRUCK: (72.0, 0.9), BUS: (72.0, 0.9),
                TRAIN: (72.0, 0.9), BICYCLE: (4.0, 0.3), MOTO: (4.5, 0.33), PED: (4.5, 0.3),
                GROUP: (3.0, 0.36), ANIMAL: (1.5, 0.09), OTHER: (2.0, 0.15)}
# measured RCS: a + b*log10(max(r, 1)) + N(0, sigma)   (cars -7 at 1 m, +12 at 40 m; peds -16 / -5)
_RCS_CURVE = {CAR: (-7.0, 11.9, 7.5), LARGE: (-2.0, 12.0, 7.5), TRUCK: (-2.0, 12.0, 7.5),
              BUS: (-2.0, 12.0, 7.5), TRAIN: (0.0, 12.0, 7.5), BICYCLE: (-13.0, 10.0, 5.0),
              MOTO: (-10.0, 11.0, 5.0), PED: (-16.0, 11.0, 4.5), GROUP: (-15.0, 11.0, 4.5),
              ANIMAL: (-18.0, 10.0, 4.0), OTHER: (-14.0, 10.0, 5.0)}


#: the switchable radar effects (fields of :class:`Effects`), all on by default
EFFECTS = ("ghosts", "clutter", "micro_doppler", "azimuth_noise", "missed")


@dataclass(frozen=True)
class Effects:
    """Which radar effects the generator simulates (``docs/data.md``, "Radar effects").

    Each is on by default, because the real data has it; switching one off leaves the
    road, the static world, the moving objects and the scan times of every sequence as
    they are and removes only that effect:

    * ``ghosts``: multipath ghosts -- 6 % of the moving objects' detections mirrored in the
      facade or guard rail on their side of the road, with the mirrored velocity, labelled static;
    * ``clutter``: Poisson(3) isolated false alarms per scan, weak (RCS ~ -20 dBsm), 30 % of
      them with a spurious Doppler of up to +-15 m/s, labelled static;
    * ``micro_doppler``: a radial Doppler spread on pedestrians, groups, animals and others
      (limbs, sigma 0.45 m/s) and on vehicles (0.08 + 0.02 * speed m/s), plus wheel returns:
      12 % of a vehicle's detections move at between 0 and 2x its speed along its heading;
      off, every point of an object has the object's velocity (and the 0.11 m/s noise);
    * ``azimuth_noise``: azimuth sigma 0.25 deg at boresight growing to 1.15 deg at the
      +-60 deg edge (``0.25 + 0.9 (az / 60 deg)**2``); off, 0.25 deg everywhere;
    * ``missed``: each detection is dropped with probability ``0.02 + 0.28 * r / 100 m``
      (2 % close by, 30 % at 100 m), on top of the static world's SNR-driven detection.
    """

    ghosts: bool = True
    clutter: bool = True
    micro_doppler: bool = True
    azimuth_noise: bool = True
    missed: bool = True

    @classmethod
    def without(cls, names) -> "Effects":
        """All effects except ``names`` (an iterable of :data:`EFFECTS` members)."""
        names = list(names or ())
        bad = [n for n in names if n not in EFFECTS]
        if bad:
            raise ValueError(f"unknown effect(s) {bad}; choose from {EFFECTS}")
        return cls(**{n: n not in names for n in EFFECTS})


def _cfar_budget(n: int) -> int:
    """How many of a scan's ``n`` static detections (strongest first) pass the adaptive
    threshold: all up to ``_CFAR_N0``; above, ``_CFAR_N0 * (n / _CFAR_N0) ** (1 - _CFAR_ALPHA)``
    -- a scene full of returns raises the sensor's CFAR threshold, so busy and quiet scans,
    and sensors looking along or across the road, differ less than their scatterers do."""
    return n if n <= _CFAR_N0 else int(round(_CFAR_N0 * (n / _CFAR_N0) ** (1.0 - _CFAR_ALPHA)))


def _miss_probability(r):
    """Per-detection drop probability of the ``missed`` effect at range ``r`` (m)."""
    return 0.02 + 0.28 * np.asarray(r) / MAX_RANGE


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------
def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _uuids(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random version-4 UUID strings as an ``S36`` array (vectorised)."""
    b = rng.integers(0, 256, size=(n, 16), dtype=np.uint8)
    b[:, 6] = (b[:, 6] & 0x0F) | 0x40
    b[:, 8] = (b[:, 8] & 0x3F) | 0x80
    hexd = np.frombuffer(b"0123456789abcdef", dtype=np.uint8)
    h = np.empty((n, 32), np.uint8)
    h[:, 0::2] = hexd[b >> 4]
    h[:, 1::2] = hexd[b & 15]
    out = np.full((n, 36), ord("-"), np.uint8)
    for src, dst in ((slice(0, 8), slice(0, 8)), (slice(8, 12), slice(9, 13)), (slice(12, 16), slice(14, 18)),
                     (slice(16, 20), slice(19, 23)), (slice(20, 32), slice(24, 36))):
        out[:, dst] = h[:, src]
    return out.view("S36").reshape(n)


def _window(yaw: float):
    """Road arc-length window ``(lo, hi)`` around the ego car that a sensor of mounting yaw
    ``yaw`` can see (its +-60 deg, 100 m wedge projected on the road direction, plus margins
    for curves and lateral offsets)."""
    th = np.linspace(yaw - FOV, yaw + FOV, 61)
    along = MAX_RANGE * np.cos(th)
    return float(min(along.min(), 0.0) - 25.0), float(max(along.max(), 0.0) + 25.0)


def _box_template(length: float, width: float, k: int = 24):
    """``k`` scatterers on a box perimeter (local frame, x forward) and their outward normals."""
    per = 2 * (length + width)
    u = (np.arange(k) + 0.5) / k * per
    pts = np.zeros((k, 2))
    nrm = np.zeros((k, 2))
    hl, hw = length / 2, width / 2
    e1 = u < length  # right side (y = -hw), rear->front
    e2 = (u >= length) & (u < length + width)  # front
    e3 = (u >= length + width) & (u < 2 * length + width)  # left side, front->rear
    e4 = u >= 2 * length + width  # rear
    pts[e1] = np.c_[-hl + u[e1], np.full(e1.sum(), -hw)]
    nrm[e1] = (0, -1)
    pts[e2] = np.c_[np.full(e2.sum(), hl), -hw + (u[e2] - length)]
    nrm[e2] = (1, 0)
    pts[e3] = np.c_[hl - (u[e3] - length - width), np.full(e3.sum(), hw)]
    nrm[e3] = (0, 1)
    pts[e4] = np.c_[np.full(e4.sum(), -hl), hw - (u[e4] - 2 * length - width)]
    nrm[e4] = (-1, 0)
    return pts, nrm


class _Road:
    """Centre line sampled every 0.5 m from ``s = -300`` to ``length + 300``; curvature piecewise constant."""

    def __init__(self, rng, length, curvy, lanes_per_dir):
        ds = 0.5
        self.s = np.arange(-300.0, length + 300.0, ds)
        kappa = np.zeros_like(self.s)
        i = int(rng.uniform(200, 350) / ds)
        while curvy and i < len(self.s):
            radius = rng.uniform(60, 300) * rng.choice([-1, 1])
            n = int(abs(radius) * rng.uniform(0.2, 0.9) / ds)
            kappa[i:i + n] = 1.0 / radius
            i += n + int(rng.uniform(60, 250) / ds)
        h0 = rng.uniform(-np.pi, np.pi)
        self.h = h0 + np.concatenate([[0], np.cumsum(kappa[:-1]) * ds])
        self.x = rng.uniform(-500, 500) + np.concatenate([[0], np.cumsum(np.cos(self.h[:-1])) * ds])
        self.y = rng.uniform(-500, 500) + np.concatenate([[0], np.cumsum(np.sin(self.h[:-1])) * ds])
        self.lanes = lanes_per_dir
        self.half_width = LANE * lanes_per_dir

    def frame(self, s):
        """Centre point (.., 2), heading (..) at arc length ``s`` (any shape)."""
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self.s, self.x)
        y = np.interp(s, self.s, self.y)
        h = np.interp(s, self.s, self.h)
        return np.stack([x, y], -1), h

    def point(self, s, d):
        """Global point at arc length ``s`` and lateral offset ``d`` (left positive); also the heading."""
        c, h = self.frame(s)
        d = np.asarray(d, dtype=np.float64)
        return c + d[..., None] * np.stack([-np.sin(h), np.cos(h)], -1), h


# ----------------------------------------------------------------------------
# one sequence
# ----------------------------------------------------------------------------
class _Sequence:
    def __init__(self, rng: np.random.Generator, number: int, category: str, duration: float, scenario: str,
                 effects: Effects = Effects()):
        self.rng = rng
        self.effects = effects
        self.number = number
        self.category = category
        self.T = duration
        self.scenario = scenario
        urban = scenario != "arterial"
        self.urban = urban
        self.lanes = 1 if (urban and rng.random() < 0.7) else 2
        self._ego_motion()
        self.road = _Road(rng, self.s_ego[-1] + 50, curvy=rng.random() < 0.7, lanes_per_dir=self.lanes)
        self._ego_poses()
        self._choose_leader()
        self._static_world()
        self._moving_objects()
        self._scan_schedule()

    # -- ego car --------------------------------------------------------------
    def _ego_motion(self):
        rng, T = self.rng, self.T
        self.t_odo = np.arange(0.0, T + 0.3, ODO_DT)
        v_cruise = rng.uniform(7, 12) if self.urban else rng.uniform(12, 17)
        # standing interval: junction sequences always stand at the start or in the middle
        self.stand = None
        if self.scenario == "junction":
            dur = rng.uniform(0.35, 0.6) * T
            t0 = 0.0 if rng.random() < 0.5 else rng.uniform(0.2, 0.35) * T
            self.stand = (t0, t0 + dur)
        elif self.urban and rng.random() < 0.35:
            dur = rng.uniform(3, 7)
            t0 = rng.uniform(0.3, 0.6) * T
            self.stand = (t0, t0 + dur)
        v = np.zeros_like(self.t_odo)
        s = np.zeros_like(self.t_odo)
        wobble = rng.uniform(0.5, 1.5) * np.sin(2 * np.pi * self.t_odo / rng.uniform(8, 20) + rng.uniform(0, 6))
        cur = 0.0 if (self.stand and self.stand[0] == 0.0) else v_cruise
        for i in range(1, len(self.t_odo)):
            t = self.t_odo[i]
            target = v_cruise + wobble[i]
            if self.stand is not None:
                a0, a1 = self.stand
                if a0 - 4.0 <= t < a1:
                    # brake so as to stop at a0 (or stay stopped)
                    target = 0.0 if t >= a0 - 0.5 else min(target, cur * 0.97)
            acc = np.clip(0.9 * (target - cur), -3.0, 1.6)
            cur = max(0.0, cur + acc * ODO_DT)
            if cur < 0.05 and target == 0.0:
                cur = 0.0
            v[i] = cur
            s[i] = s[i - 1] + cur * ODO_DT
        v[0] = v[1] if len(v) > 1 else 0.0
        self.v_ego = v
        self.s_ego = s
        self.d_ego = -LANE / 2

    def _ego_poses(self):
        p, h = self.road.point(self.s_ego, np.full_like(self.s_ego, self.d_ego))
        self.odo_xy = p
        self.odo_yaw = h
        dp = np.gradient(p, ODO_DT, axis=0)
        self.odo_vx = np.hypot(dp[:, 0], dp[:, 1])
        self.odo_yaw_rate = np.gradient(h, ODO_DT)
        self.odo_yaw_rate[self.odo_vx == 0] = 0.0

    def ego_at(self, t):
        """Interpolated ego pose ``(x, y, yaw)``, ``vx``, ``yaw_rate`` and road ``s`` at time ``t``."""
        x = np.interp(t, self.t_odo, self.odo_xy[:, 0])
        y = np.interp(t, self.t_odo, self.odo_xy[:, 1])
        yaw = np.interp(t, self.t_odo, self.odo_yaw)
        return (x, y, yaw, np.interp(t, self.t_odo, self.odo_vx),
                np.interp(t, self.t_odo, self.odo_yaw_rate), np.interp(t, self.t_odo, self.s_ego))

    # -- static world ---------------------------------------------------------
    def _static_world(self):
        rng, road = self.rng, self.road
        W = road.half_width
        s_lo, s_hi = self.s_ego[0] - 150, self.s_ego[-1] + 150
        S, D, R, NS, ND, KIND = [], [], [], [], [], []  # road coords, base rcs, normal in (t, n), kind

        def add(s, d, rcs, ns=0.0, nd=0.0, kind=0):
            s = np.atleast_1d(np.asarray(s, float))
            S.append(s)
            D.append(np.broadcast_to(np.asarray(d, float), s.shape).copy())
            R.append(np.broadcast_to(np.asarray(rcs, float), s.shape).copy())
            NS.append(np.broadcast_to(np.asarray(ns, float), s.shape).copy())
            ND.append(np.broadcast_to(np.asarray(nd, float), s.shape).copy())
            KIND.append(np.full(s.shape, kind, np.int8))

        # junction of the standing interval: where the ego car stops (+ a leader) lies the stop line
        self.s_junction = None
        if self.stand is not None:
            s_stop = float(np.interp(self.stand[0] + 0.5, self.t_odo, self.s_ego))
            front = s_stop + (self.leader["gap"] + self.leader["L"] / 2 if self.leader else 3.9)
            # stop line 1 m after the queue's front, a 3 m crosswalk, then the crossing road (half width 3.5 m)
            self.s_junction = front + 8.0
        self.sidewalk = (W + 2.4, W + 5.0) if self.urban else (W + 1.5, W + 3.0)
        for side in (-1, 1):
            # parked cars in the parking strip (urban), guard rail otherwise
            park_d = side * (W + 1.1)
            if self.urban:
                s = s_lo
                while s < s_hi:
                    if rng.random() < 0.75:
                        self._parked_car(add, s + 2.3, park_d, side)
                        s += 4.6 + rng.exponential(1.5)
                    else:
                        s += rng.uniform(5, 30)
            else:
                s = np.arange(s_lo, s_hi, 1.0)
                keep = rng.random(len(s)) < 0.9
                add(s[keep], side * (W + 0.8) + rng.normal(0, 0.03, keep.sum()),
                    rng.normal(2.0, 3.0, keep.sum()), kind=2)
            # curb stones: weak returns along the road edge
            s = np.arange(s_lo, s_hi, 1.5) + rng.uniform(0, 1.5)
            add(s, side * W + rng.normal(0, 0.05, len(s)), rng.normal(-14, 3, len(s)), kind=3)
            # poles / street lights / signs
            s = s_lo + np.cumsum(rng.uniform(15, 35, int((s_hi - s_lo) / 15) + 1))
            s = s[s < s_hi]
            add(s, side * (self.sidewalk[0] - 0.3) + rng.normal(0, 0.1, len(s)), rng.normal(6, 3, len(s)), kind=4)
            # building blocks (urban) or sparse houses / trees (arterial)
            s = s_lo
            while s < s_hi:
                length = rng.uniform(12, 45)
                gap = rng.uniform(0, 6) if rng.random() < 0.7 else rng.uniform(8, 25)
                if self.s_junction is not None and abs(s + length / 2 - self.s_junction) < length / 2 + 12:
                    s = self.s_junction + 12  # side street of the junction
                    continue
                if self.urban or rng.random() < 0.35:
                    off = side * (self.sidewalk[1] + rng.uniform(0.2, 5.0 if self.urban else 15.0))
                    self._facade(add, s, length, off, side)
                else:
                    n_tree = rng.poisson(length / 8)
                    ts = s + rng.uniform(0, length, n_tree)
                    td = side * (self.sidewalk[1] + rng.uniform(1, 12, n_tree))
                    for k in range(n_tree):
                        m = rng.integers(3, 8)
                        add(ts[k] + rng.normal(0, 0.7, m), td[k] + rng.normal(0, 0.7, m), rng.normal(-5, 4, m), kind=5)
                s += length + gap
            # ground / vegetation clutter behind the sidewalk
            n = rng.poisson((s_hi - s_lo) * 3.6)
            add(rng.uniform(s_lo, s_hi, n), side * (W + rng.exponential(12.0, n)), rng.normal(-12, 5, n), kind=6)
        s, d, rcs, kind = np.concatenate(S), np.concatenate(D), np.concatenate(R), np.concatenate(KIND)
        ns, nd = np.concatenate(NS), np.concatenate(ND)
        if self.s_junction is not None:  # the crossing road: no parked cars, rails, curbs, poles or ground on it
            near = np.abs(s - self.s_junction)
            keep = ~(((near < 8.0) & np.isin(kind, (1, 2, 3, 4))) | ((near < 4.0) & (kind == 6)))
            s, d, rcs, kind, ns, nd = s[keep], d[keep], rcs[keep], kind[keep], ns[keep], nd[keep]
        p, h = road.point(s, d)
        ch, sh = np.cos(h), np.sin(h)
        normal = np.stack([ns * ch - nd * sh, ns * sh + nd * ch], -1)
        order = np.argsort(s)
        self.st_xy = p[order]
        self.st_s = s[order]
        self.st_rcs = rcs[order]
        self.st_normal = normal[order]
        self.st_kind = kind[order]
        self.st_solid = np.isin(self.st_kind, _SOLID_KINDS)
        # reflecting walls for multipath ghosts: lateral offset per side (facade or guard rail)
        self.wall_d = {-1: -(W + 0.8) if not self.urban else -(self.sidewalk[1] + 2.5),
                       1: (W + 0.8) if not self.urban else (self.sidewalk[1] + 2.5)}

    def _parked_car(self, add, s_c, d_c, side):
        rng = self.rng
        L, Wd = rng.uniform(3.9, 5.0), rng.uniform(1.7, 1.95)
        pts, nrm = _box_template(L, Wd, 14)
        pts = pts + rng.normal(0, 0.05, pts.shape)
        add(s_c + pts[:, 0], d_c + pts[:, 1], rng.normal(4.0, 5.0, len(pts)), nrm[:, 0], nrm[:, 1], kind=1)

    def _facade(self, add, s0, length, d, side):
        rng = self.rng
        n = max(2, int(length / rng.uniform(0.3, 0.6)))
        s = s0 + np.sort(rng.uniform(0, length, n))
        rough = rng.normal(0, 0.15, n)
        # facade faces the road: normal = -side in the (t, n) basis
        add(s, d + rough, rng.normal(3.0, 6.0, n), 0.0, -side, kind=7)
        # corners: strong omnidirectional reflectors; side walls reaching back from the corners
        add(np.array([s0, s0 + length]), np.array([d, d]), rng.normal(14.0, 3.0, 2), kind=8)
        depth = rng.uniform(5, 12)
        m = max(2, int(depth / 0.8))
        dd = d + side * np.linspace(0.3, depth, m)
        add(np.full(m, s0), dd, rng.normal(2, 5, m), -1.0, 0.0, kind=7)
        add(np.full(m, s0 + length), dd, rng.normal(2, 5, m), 1.0, 0.0, kind=7)

    # -- moving objects --------------------------------------------------------
    def _car_dims(self, label):
        rng = self.rng
        if label == CAR:
            return rng.uniform(3.9, 5.1), rng.uniform(1.7, 2.0)
        if label == BUS:
            return rng.uniform(11, 13.5), 2.55
        if label == TRUCK:
            return rng.uniform(7, 12), 2.5
        return rng.uniform(5.5, 7.5), 2.1  # large vehicle: vans

    def _big_label(self):
        return self.rng.choice([LARGE, TRUCK, BUS], p=[0.35, 0.35, 0.3])

    def _choose_leader(self):
        """A vehicle ahead that the ego car follows: it replays the ego speed profile ``tau`` s earlier."""
        rng = self.rng
        self.leader = None
        if rng.random() < 0.55:
            lab = CAR if rng.random() < 0.65 else self._big_label()
            L, Wd = self._car_dims(lab)
            self.leader = dict(label=lab, L=L, W=Wd, kind="follow", tau=rng.uniform(1.0, 2.0),
                               gap=3.9 + 4.0 + L / 2 + rng.uniform(0.5, 1.5), d=self.d_ego, t0=0.0, t1=self.T,
                               track=None)

    def _moving_objects(self):
        rng, road, T = self.rng, self.road, self.T
        W = road.half_width
        objs = []  # dicts: label, L, W, kind ('road'|'follow'|'line'), params, t0, t1, track

        car_dims, big_label = self._car_dims, self._big_label

        def road_obj(label, L, Wd, s0, d, v, t0=0.0, t1=None, track=None):
            objs.append(dict(label=label, L=L, W=Wd, kind="road", s0=s0, d=d, v=v, t0=t0,
                             t1=T if t1 is None else t1, track=track))

        s_end = self.s_ego[-1]
        # 1. a vehicle ahead that the ego car follows (replays the ego speed profile ahead of time)
        if self.leader is not None:
            objs.append(self.leader)
        def lane_label():
            r = rng.random()
            return CAR if r < 0.66 else (MOTO if r < 0.69 else big_label())

        def lane_flow(d, v, headway_s, s_from, s_to, oncoming):
            """Vehicles of one lane at one common speed ``v`` (so they never run into each other),
            spaced by exponential time headways (plus their lengths and 5 m) over ``[s_from, s_to]``
            at t = 0."""
            s = s_from + rng.uniform(0, v * headway_s)
            prev_half = 0.0
            while s < s_to:
                lab = lane_label()
                L, Wd = car_dims(lab) if lab != MOTO else (2.1, 0.8)
                s += prev_half + L / 2
                vv = v
                ok = True
                if oncoming and self.s_junction is not None:
                    tj = (s - self.s_junction) / vv
                    ok = not (self.stand[0] - 1 < tj < self.stand[1] + 1)  # cross traffic has green then
                if ok:
                    road_obj(lab, L, Wd, s, d, -vv if oncoming else vv)
                prev_half = L / 2
                s += 5.0 + v * rng.exponential(headway_s)

        s0, s1 = float(self.s_ego[0]), float(self.s_ego[-1])
        # 2. oncoming traffic, one flow per lane
        for lane in range(self.lanes):
            v = rng.uniform(7, 13) if self.urban else rng.uniform(12, 20)
            headway = 60.0 / (7.0 if self.urban else 10.0)
            lane_flow(LANE / 2 + lane * LANE, v, headway, s0 - 60, s1 + v * T + 120, oncoming=True)
        # 3. same-direction traffic in the second lane (overtaking / being overtaken)
        if self.lanes == 2:
            v = max(3.0, float(self.v_ego.mean()) + rng.uniform(-4, 5))
            lane_flow(-LANE * 1.5, v, 6.5, s0 - v * T - 120, s1 + 120, oncoming=False)
        # 4. cyclists on the bike path along the sidewalk, either direction
        bike_d = self.sidewalk[0] + 0.4
        for _ in range(rng.poisson(0.05 * T)):
            v = rng.uniform(3.5, 7)
            direction = 1 if rng.random() < 0.6 else -1
            t_pass = rng.uniform(0, T)
            s_pass = float(np.interp(t_pass, self.t_odo, self.s_ego)) + rng.uniform(5, 25)
            road_obj(BICYCLE, 1.9, 0.7, s_pass - direction * v * t_pass, -direction * bike_d, direction * v)
        # 5. pedestrians and groups on the sidewalks around the ego car's path
        span = (self.s_ego[0] - 60, s_end + 80)
        dens = 0.016 if self.urban else 0.004
        walk_lo, walk_hi = self.sidewalk
        for side in (-1, 1):
            for _ in range(rng.poisson(dens * (span[1] - span[0]))):
                s0 = rng.uniform(*span)
                v = rng.uniform(0.8, 1.7) * rng.choice([-1, 1])
                d = side * rng.uniform(walk_lo + 1.0, walk_hi - 0.3)
                r = rng.random()
                if r < 0.4:
                    road_obj(PED, 0.5, 0.5, s0, d, v)
                    if rng.random() < 0.04:  # a dog on a leash
                        road_obj(ANIMAL, 0.7, 0.3, s0 + 0.8, d + 0.3 * side, v)
                elif r < 0.97:
                    m = rng.integers(2, 7)
                    track = _uuids(rng, 1)[0]
                    for k in range(m):
                        road_obj(GROUP, 0.5, 0.5, s0 + rng.uniform(-1.2, 1.2), d + rng.uniform(-0.6, 0.6) * side,
                                 v * rng.uniform(0.97, 1.03), track=track)
                else:
                    road_obj(OTHER, 0.8, 0.6, s0, d, v)  # a pushed cart / scooter
        # 6. junction: pedestrians crossing in front of the standing ego car and cross traffic
        if self.s_junction is not None:
            a0, a1 = self.stand
            pj, hj = road.frame(self.s_junction)
            nj = np.array([-np.sin(hj), np.cos(hj)])
            tj = np.array([np.cos(hj), np.sin(hj)])
            cross_w = self.s_junction - 5.0  # crosswalk centre s
            pc, hc = road.frame(cross_w)
            nc = np.array([-np.sin(hc), np.cos(hc)])
            tc = np.array([np.cos(hc), np.sin(hc)])
            for _ in range(rng.poisson(0.12 * (a1 - a0)) if a1 - a0 > 4 else 0):
                t0 = rng.uniform(a0, a1 - 3)
                v = rng.uniform(1.0, 1.6)
                dirn = rng.choice([-1, 1])
                start = pc + tc * rng.uniform(-1.5, 1.5) - dirn * nc * (walk_lo + 1)
                lab = PED if rng.random() < 0.5 else GROUP
                m = 1 if lab == PED else rng.integers(2, 5)
                track = _uuids(rng, 1)[0] if m > 1 else None
                for k in range(m):
                    off = tc * rng.uniform(-1, 1) + nc * rng.uniform(-0.6, 0.6) if m > 1 else 0
                    objs.append(dict(label=lab, L=0.5, W=0.5, kind="line", p0=start + off, vel=dirn * nc * v,
                                     t0=t0, t1=t0 + 2 * (walk_lo + 1) / v, track=track))
            for _ in range(rng.poisson(0.35 * (a1 - a0)) if a1 - a0 > 2 else 0):
                lab = CAR if rng.random() < 0.75 else big_label()
                L, Wd = car_dims(lab)
                v = rng.uniform(6, 13)
                dirn = rng.choice([-1, 1])
                lane_off = LANE / 2 * dirn  # drive on the right of the crossing road
                t_c = rng.uniform(a0 + 1, a1)  # time at the junction centre
                p_c = pj - tj * lane_off
                vel = dirn * nj * v
                objs.append(dict(label=lab, L=L, W=Wd, kind="line", p0=p_c - vel * t_c, vel=vel,
                                 t0=max(0.0, t_c - 80 / v), t1=min(T, t_c + 80 / v), track=None))
        self.objects = objs

    def object_states(self, t: np.ndarray):
        """Positions (S, M, 2), headings (S, M), velocities (S, M, 2), active (S, M) at times ``t`` (S,)."""
        t = np.asarray(t, np.float64)
        M = len(self.objects)
        pos = np.zeros((len(t), M, 2))
        head = np.zeros((len(t), M))
        vel = np.zeros((len(t), M, 2))
        act = np.zeros((len(t), M), bool)
        for m, o in enumerate(self.objects):
            if o["kind"] == "line":
                pos[:, m] = o["p0"] + t[:, None] * o["vel"]
                vel[:, m] = o["vel"]
                head[:, m] = np.arctan2(o["vel"][1], o["vel"][0])
            else:
                if o["kind"] == "road":
                    s = o["s0"] + o["v"] * t
                    v = np.full_like(t, o["v"])
                else:  # follow: replay the ego car's profile tau seconds ahead, gap metres ahead
                    s = np.interp(t + o["tau"], self.t_odo, self.s_ego, right=np.nan) + o["gap"]
                    v = np.interp(t + o["tau"], self.t_odo, self.v_ego, right=np.nan)
                    last = ~np.isnan(s)
                    if (~last).any():  # beyond the end of the ego track: keep cruising
                        t_last = self.t_odo[-1] - o["tau"]
                        s = np.where(last, s, self.s_ego[-1] + o["gap"] + self.v_ego[-1] * (t - t_last))
                        v = np.where(last, v, self.v_ego[-1])
                p, h = self.road.point(s, np.full_like(s, o["d"]))
                pos[:, m] = p
                head[:, m] = h + (np.pi if (o["kind"] == "road" and o["v"] < 0) else 0.0)
                vel[:, m] = np.abs(v)[:, None] * np.stack([np.cos(head[:, m]), np.sin(head[:, m])], -1)
            act[:, m] = (t >= o["t0"]) & (t <= o["t1"])
        return pos, head, vel, act

    # -- scans --------------------------------------------------------------------
    def _scan_schedule(self):
        rng = self.rng
        order = rng.permutation([1, 2, 3, 4])
        offsets = np.arange(4) * SCAN_GAP_S
        t, times, sensors = rng.uniform(0.0, 0.01), [], []
        while t < self.T:
            skip = rng.integers(0, 4) if rng.random() < 0.03 else -1
            for k in range(4):
                if k != skip:
                    times.append(t + offsets[k] + rng.normal(0, 0.0004))
                    sensors.append(order[k])
            t += CYCLE_S + rng.normal(0, 0.0005)
        self.scan_t = np.array(times)
        self.scan_sensor = np.array(sensors, dtype=np.int64)
        # odometry starts a little after the first scan: the first scans have no pose (NaN x_seq)
        self.odo_start = 0.03
        self.t_odo_rows = np.arange(self.odo_start, self.t_odo[-1] - 0.2, ODO_DT)  # times of the written rows

    def simulate(self, mountings):
        rng = self.rng
        pos, head, vel, act = self.object_states(self.scan_t)
        self.table = _ObjectTable.of(self.objects, rng)
        out, scans = [], []
        row = 0
        for j, t in enumerate(self.scan_t):
            sid = int(self.scan_sensor[j])
            det = self._scan(self._scan_context(t, sid, mountings[sid], pos[j], head[j], vel[j], act[j]))
            scans.append((t, sid, row, row + len(det), self._odometry_row(t)))
            row += len(det)
            out.append(det)
        radar = np.concatenate(out) if out else np.zeros(0, RADAR_DTYPE)
        radar["uuid"] = _uuids(rng, len(radar))
        t_rows = self.t_odo_rows
        odo = np.zeros(len(t_rows), ODOMETRY_DTYPE)
        odo["x_seq"] = np.interp(t_rows, self.t_odo, self.odo_xy[:, 0])
        odo["y_seq"] = np.interp(t_rows, self.t_odo, self.odo_xy[:, 1])
        odo["yaw_seq"] = np.interp(t_rows, self.t_odo, self.odo_yaw)
        odo["vx"] = np.interp(t_rows, self.t_odo, self.odo_vx)
        odo["yaw_rate"] = np.interp(t_rows, self.t_odo, self.odo_yaw_rate)
        return radar, odo, scans, t_rows

    def _odometry_row(self, t: float) -> int:
        """Index of the odometry row written for a scan at time ``t`` (the nearest one)."""
        return int(np.clip(np.round((t - self.odo_start) / ODO_DT), 0, len(self.t_odo_rows) - 1))

    # -- one scan: its stages over a _ScanContext ------------------------------------
    def _scan_context(self, t, sid, mount, pos, head, vel, act) -> "_ScanContext":
        ex, ey, eyaw, _, _, s_e = self.ego_at(t)
        # odometry row of this scan: vx / yaw_rate used for the compensation
        t_row = self.t_odo_rows[self._odometry_row(t)]
        mx, my, myaw = mount
        ce, se = np.cos(eyaw), np.sin(eyaw)
        vx_t = float(np.interp(t, self.t_odo, self.odo_vx))
        w_t = float(np.interp(t, self.t_odo, self.odo_yaw_rate))
        v_s_car = np.array([vx_t - w_t * my, w_t * mx])  # true sensor velocity, car frame
        return _ScanContext(
            t=t, sid=sid, mount=mount, ego=(ex, ey, ce, se), s_e=s_e,
            sp=np.array([ex + ce * mx - se * my, ey + se * mx + ce * my]),  # sensor position, global
            sh=eyaw + myaw,  # sensor boresight, global
            v_s=np.array([ce * v_s_car[0] - se * v_s_car[1], se * v_s_car[0] + ce * v_s_car[1]]),
            vx_o=float(np.interp(t_row, self.t_odo, self.odo_vx)),
            w_o=float(np.interp(t_row, self.t_odo, self.odo_yaw_rate)),
            pos=pos, head=head, vel=vel, act=act)

    def _scan(self, ctx: "_ScanContext") -> np.ndarray:
        """The detections of one scan: static scene, moving objects, occlusion between them,
        clutter, then measurement noise and the frames of the written fields."""
        st = self._static_in_view(ctx)
        mv = self._objects_in_view(ctx)
        occ = self._occlusion(st, mv)
        self._static_detections(ctx, st, occ)
        if mv is not None:
            self._object_detections(ctx, mv, occ)
        if self.effects.clutter:
            self._clutter(ctx)
        return self._measure(ctx)

    def _static_in_view(self, ctx) -> "_StaticView":
        """Static scatterers in the field of view that face the sensor (or reflect in all directions)."""
        lo, hi = _window(ctx.mount[2])
        a, b = np.searchsorted(self.st_s, [ctx.s_e + lo, ctx.s_e + hi])
        xy = self.st_xy[a:b]
        rel = xy - ctx.sp
        r = np.hypot(rel[:, 0], rel[:, 1])
        az = _wrap(np.arctan2(rel[:, 1], rel[:, 0]) - ctx.sh)
        m = (r > 0.5) & (r < MAX_RANGE) & (np.abs(az) < FOV)
        nrm = self.st_normal[a:b]
        cos_inc = -(nrm[:, 0] * rel[:, 0] + nrm[:, 1] * rel[:, 1]) / np.maximum(r, 1e-6)
        omni = (nrm == 0).all(axis=1)
        m &= omni | (cos_inc > 0.05)
        idx = np.flatnonzero(m)
        return _StaticView(xy=xy[idx], rcs=self.st_rcs[a:b][idx], r=r[idx], az=az[idx],
                           solid=self.st_solid[a:b][idx], omni=omni[idx], cos_inc=cos_inc[idx])

    def _objects_in_view(self, ctx) -> "_ObjectView | None":
        """The box scatterers of the active moving objects near the sensor; ``None`` if there are none."""
        if not len(self.table.labels):
            return None
        rel_c = ctx.pos - ctx.sp
        rc = np.hypot(rel_c[:, 0], rel_c[:, 1])
        # objects whose box (radius <= 7 m: the longest bus) may reach into the field of view
        az_c = _wrap(np.arctan2(rel_c[:, 1], rel_c[:, 0]) - ctx.sh)
        reach = FOV + np.arcsin(np.minimum(1.0, 7.0 / np.maximum(rc, 1e-6)))
        cand = np.flatnonzero(ctx.act & (rc < MAX_RANGE + 8) & (rc > 0.5) & (np.abs(az_c) < reach))
        if not len(cand):
            return None
        ch, shh = np.cos(ctx.head[cand])[:, None], np.sin(ctx.head[cand])[:, None]
        tp, tn = self.table.tpl_pts[cand], self.table.tpl_nrm[cand]
        gp = np.stack([ch * tp[..., 0] - shh * tp[..., 1], shh * tp[..., 0] + ch * tp[..., 1]], -1) \
            + ctx.pos[cand][:, None, :]
        gn = np.stack([ch * tn[..., 0] - shh * tn[..., 1], shh * tn[..., 0] + ch * tn[..., 1]], -1)
        rel = gp - ctx.sp
        r = np.hypot(rel[..., 0], rel[..., 1])
        az = _wrap(np.arctan2(rel[..., 1], rel[..., 0]) - ctx.sh)
        facing = (gn * rel).sum(-1) < 0
        infov = facing & (np.abs(az) < FOV) & (r < MAX_RANGE) & (r > 0.3)
        return _ObjectView(cand=cand, gp=gp, gn=gn, rel=rel, r=r, az=az, facing=facing, infov=infov)

    def _occlusion(self, st, mv) -> "_Occlusion":
        """An azimuth buffer (0.5 deg) of the nearest solid surface (facades, parked and moving
        vehicles); what lies more than 1 m behind it is hidden with probability 0.85 (the rest
        reaches the sensor under vehicles, through gaps, by diffraction)."""
        n_bins = int(np.ceil(2 * FOV / _OCC_BIN))
        buf = np.full(n_bins + 1, np.inf)
        bin_st = ((st.az + FOV) / _OCC_BIN).astype(np.int64)
        np.minimum.at(buf, bin_st[st.solid], st.r[st.solid])
        bin_mv = None
        if mv is not None:
            solid_mv = self.table.solid[mv.cand][:, None] & mv.infov
            bin_mv = np.clip(((mv.az + FOV) / _OCC_BIN).astype(np.int64), 0, n_bins)
            np.minimum.at(buf, bin_mv[solid_mv], mv.r[solid_mv])
        hidden_st = (st.r > buf[bin_st] + 1.0) & (self.rng.random(len(st.r)) < 0.85)
        return _Occlusion(buf=buf, bin_mv=bin_mv, hidden_st=hidden_st)

    def _static_detections(self, ctx, st, occ) -> None:
        """Static detections: Swerling-1 probability from the SNR, the strongest per resolution cell."""
        rng = self.rng
        inc_gain = np.where(st.omni, 1.0, 0.25 + 0.75 * np.abs(st.cos_inc) ** 2)
        u = (st.xy - ctx.sp) / st.r[:, None]
        vr_raw = -(u @ ctx.v_s)
        # clutter-limited zero-Doppler cells: the CFAR threshold is higher where all the static
        # world piles up (everything, when the ego car stands)
        snr_db = (st.rcs + 10 * np.log10(inc_gain) + 20 * np.log10(np.cos(st.az) ** 2 + 0.05)
                  - 40 * np.log10(np.maximum(st.r, 1.0)) + 94.0 - 18.0 * (np.abs(vr_raw) < 0.3))
        snr = 10 ** (snr_db / 10)
        pd = 1e-4 ** (1.0 / (1.0 + snr))
        hit = np.flatnonzero((rng.random(len(st.r)) < pd) & ~occ.hidden_st)
        r_, snr_db, vr_raw = st.r[hit], snr_db[hit], vr_raw[hit]
        # resolution cells (0.15 m range x 0.1 m/s Doppler): keep the strongest scatterer per cell
        cell = np.round(r_ / 0.15).astype(np.int64) * 100000 + np.round(vr_raw / 0.1).astype(np.int64)
        o = np.argsort(-snr_db, kind="stable")
        _, first = np.unique(cell[o], return_index=True)
        keep = o[np.sort(first)]  # strongest scatterer per cell, strongest cells first
        keep = keep[:_cfar_budget(len(keep))]
        n_st = len(keep)
        ctx.add_static(st.xy[hit[keep]], np.zeros((n_st, 2)),
                       st.rcs[hit[keep]] + 6.0 * np.log10(np.maximum(r_[keep], 1.0)) + rng.normal(0, 3, n_st))

    def _object_detections(self, ctx, mv, occ) -> None:
        """Detections of the moving objects: a count from the class curve on the visible,
        unoccluded sides, micro-Doppler, RCS by class and range, and multipath ghosts."""
        rng, tb = self.rng, self.table
        cand, r = mv.cand, mv.r
        visible = mv.infov & ~((r > occ.buf[occ.bin_mv] + 1.0) & (rng.random(r.shape) < 0.85))
        n_face = np.maximum(mv.facing.sum(1), 1)
        n_fov = visible.sum(1)
        # the count curve at the mean range of the visible scatterers (the range the statistic uses)
        r_vis = np.maximum((r * visible).sum(1) / np.maximum(n_fov, 1), 1.0)
        edge = np.cos(np.minimum(np.abs(mv.az).min(1), FOV)) ** 0.5
        expect = tb.ca[cand] * r_vis ** (-tb.cb[cand]) * np.sqrt(n_fov / n_face) * edge
        cnt = np.minimum(rng.poisson(expect), n_fov)
        # choose which facing scatterers respond: weighted towards specular ones (Gumbel top-k)
        spec = np.abs((mv.gn * mv.rel).sum(-1)) / np.maximum(r, 1e-6)
        key = np.where(visible, np.log(0.15 + spec ** 2) + rng.gumbel(size=r.shape), -np.inf)
        order = np.argsort(-key, axis=1)
        ci, pos = np.nonzero(np.arange(key.shape[1]) < cnt[:, None])
        ki = order[ci, pos]
        obj = cand[ci]
        vv = ctx.vel[obj].copy()
        if self.effects.micro_doppler:
            vv = self._micro_doppler(vv, mv.rel[ci, ki] / r[ci, ki][:, None], tb.ped[obj])
        rr = np.maximum(r[ci, ki], 1.0)
        rcs = tb.rcs_a[obj] + tb.rcs_b[obj] * np.log10(rr) + rng.normal(0, tb.rcs_s[obj])
        ctx.add(mv.gp[ci, ki], vv, rcs, tb.labels[obj], tb.tracks[obj])
        if self.effects.ghosts:
            self._ghosts(ctx, mv.gp[ci, ki], ctx.vel[obj], rcs)

    def _micro_doppler(self, vel, u, ped) -> np.ndarray:
        """Velocities ``vel`` (n, 2) of object detections seen along unit vectors ``u`` with
        micro-Doppler: a radial spread (limbs of pedestrians; vehicle bodies, growing with
        speed) and, on 12 % of a vehicle's detections, a wheel moving at 0-2x the speed."""
        rng = self.rng
        spd = np.hypot(vel[:, 0], vel[:, 1])
        jitter = np.where(ped, 0.45, 0.08 + 0.02 * spd)
        wheel = ~ped & (rng.random(len(vel)) < 0.12)
        vel = vel * np.where(wheel, rng.uniform(0.0, 2.0, len(vel)), 1.0)[:, None]
        return vel + u * rng.normal(0, jitter)[:, None]

    def _ghosts(self, ctx, points, vel, rcs) -> None:
        """Multipath ghosts: some object detections mirrored in the facade / guard rail on
        their side of the road, labelled static."""
        rng = self.rng
        g = rng.random(len(points)) < 0.06
        if not g.any():
            return
        pr, hr = self.road.frame(ctx.s_e)
        nr = np.array([-np.sin(hr), np.cos(hr)])
        gpnt = points[g]
        dt_ = (gpnt - pr) @ nr
        side = np.where(dt_ >= 0, 1, -1)
        dw = np.where(side > 0, self.wall_d[1], self.wall_d[-1])
        ok = np.abs(dt_) < np.abs(dw)
        gpos = gpnt + (2 * (dw - dt_))[:, None] * nr
        gvel = vel[g] - 2 * (vel[g] @ nr)[:, None] * nr
        ctx.add_static(gpos[ok], gvel[ok], (rcs[g] - rng.uniform(5, 12, g.sum()))[ok])

    def _clutter(self, ctx) -> None:
        """Random false alarms, some with spurious Doppler, labelled static."""
        rng = self.rng
        n_cl = rng.poisson(3.0)
        rcl = MAX_RANGE * rng.random(n_cl) ** 1.5
        acl = ctx.sh + rng.uniform(-FOV, FOV, n_cl)
        vcl = np.zeros((n_cl, 2))
        spur = rng.random(n_cl) < 0.3
        vcl[spur] = np.stack([np.cos(acl[spur]), np.sin(acl[spur])], -1) * rng.uniform(-15, 15, spur.sum())[:, None]
        ctx.add_static(ctx.sp + rcl[:, None] * np.stack([np.cos(acl), np.sin(acl)], -1), vcl, rng.normal(-20, 5, n_cl))

    def _measure(self, ctx) -> np.ndarray:
        """Measurement noise on range, azimuth and Doppler; the sensor's field of view; the
        written fields in the sensor, car and sequence frames, listed by azimuth."""
        rng = self.rng
        P, V = np.concatenate(ctx.P), np.concatenate(ctx.V)
        rel = P - ctx.sp
        r_true = np.hypot(rel[:, 0], rel[:, 1])
        az_true = _wrap(np.arctan2(rel[:, 1], rel[:, 0]) - ctx.sh)
        inside = (r_true > 0.3) & (r_true < MAX_RANGE) & (np.abs(az_true) < FOV)
        V, r_true, az_true = V[inside], r_true[inside], az_true[inside]
        rcs = np.concatenate(ctx.RCS)[inside]
        lab = np.concatenate(ctx.LAB)[inside]
        trk = np.concatenate(ctx.TRK)[inside]
        n = len(r_true)
        u = rel[inside] / r_true[:, None]
        vr_true = ((V - ctx.v_s) * u).sum(1)  # radial velocity of target relative to sensor
        rng_m = r_true + rng.normal(0, 0.04, n)
        growth = 0.9 * (az_true / FOV) ** 2 if self.effects.azimuth_noise else 0.0
        az_m = az_true + rng.normal(0, 1, n) * np.deg2rad(0.25 + growth)
        vr_m = vr_true + rng.normal(0, 0.11, n)
        seen = (np.abs(az_m) < FOV) & (rng_m > 0.3) & (rng_m < MAX_RANGE)  # the sensor reports its FoV only
        if self.effects.missed:
            seen &= rng.random(n) >= _miss_probability(r_true)
        rng_m, az_m, vr_m, rcs, lab, trk = rng_m[seen], az_m[seen], vr_m[seen], rcs[seen], lab[seen], trk[seen]
        n = len(rng_m)
        mx, my, myaw = ctx.mount
        ex, ey, ce, se = ctx.ego
        phi = az_m + myaw
        vr_comp = vr_m + (ctx.vx_o - ctx.w_o * my) * np.cos(phi) + (ctx.w_o * mx) * np.sin(phi)
        x_cc = mx + rng_m * np.cos(phi)
        y_cc = my + rng_m * np.sin(phi)
        x_seq = ex + ce * x_cc - se * y_cc
        y_seq = ey + se * x_cc + ce * y_cc
        if ctx.t < self.odo_start:  # no odometry yet: no global position, no compensation
            x_seq = np.full(n, np.nan)
            y_seq = np.full(n, np.nan)
            vr_comp = np.full(n, np.nan)
        return _radar_rows(ctx.sid, dict(range_sc=rng_m, azimuth_sc=az_m, rcs=np.maximum(rcs, -30.6),
                                         vr=vr_m, vr_compensated=vr_comp, x_cc=x_cc, y_cc=y_cc, x_seq=x_seq,
                                         y_seq=y_seq, track_id=trk, label_id=lab))


def _radar_rows(sid: int, fields: dict) -> np.ndarray:
    """``radar_data`` rows of one scan of sensor ``sid`` from per-detection ``fields``,
    listed by azimuth as a sensor would (``timestamp`` and ``uuid`` are filled by the caller)."""
    o = np.argsort(fields["azimuth_sc"], kind="stable")
    det = np.zeros(len(o), RADAR_DTYPE)
    det["sensor_id"] = sid
    for name, values in fields.items():
        det[name] = values[o]
    return det


# ----------------------------------------------------------------------------
# what the stages of one scan share
# ----------------------------------------------------------------------------
@dataclass
class _ObjectTable:
    """Per-object constants of a sequence's moving objects (index = object)."""

    labels: np.ndarray  # raw label ids
    tracks: np.ndarray  # S36 track ids (a pedestrian group's members share one)
    tpl_pts: np.ndarray  # (M, _TPL, 2) box scatterers, object frame
    tpl_nrm: np.ndarray  # (M, _TPL, 2) their outward normals
    ca: np.ndarray  # count curve n(r) = ca * r ** -cb
    cb: np.ndarray
    rcs_a: np.ndarray  # RCS curve a + b * log10(r) + N(0, s)
    rcs_b: np.ndarray
    rcs_s: np.ndarray
    solid: np.ndarray  # vehicles: hide what is behind them
    ped: np.ndarray  # pedestrians, groups, animals, others: strong micro-Doppler

    @classmethod
    def of(cls, objects: list, rng: np.random.Generator) -> "_ObjectTable":
        labels = np.array([o["label"] for o in objects], dtype=np.int64)
        tracks = np.empty(len(objects), dtype="S36")
        own = _uuids(rng, len(objects))
        for m, o in enumerate(objects):
            tracks[m] = o["track"] if o["track"] is not None else own[m]
        templates = [_box_template(o["L"], o["W"], _TPL) for o in objects]
        tpl = [np.stack([tp[k] for tp in templates]) if objects else np.zeros((0, _TPL, 2)) for k in (0, 1)]
        curve = lambda table, k: np.array([table[lab][k] for lab in labels])  # noqa: E731
        return cls(labels=labels, tracks=tracks, tpl_pts=tpl[0], tpl_nrm=tpl[1],
                   ca=curve(_COUNT_CURVE, 0), cb=curve(_COUNT_CURVE, 1),
                   rcs_a=curve(_RCS_CURVE, 0), rcs_b=curve(_RCS_CURVE, 1), rcs_s=curve(_RCS_CURVE, 2),
                   solid=np.isin(labels, _SOLID_LABELS), ped=np.isin(labels, (PED, GROUP, ANIMAL, OTHER)))


@dataclass
class _ScanContext:
    """One scan of one sensor: its time and sensor, the ego motion, the objects' states at
    that time, and the detections (true position, velocity, RCS, label, track) that the
    stages append before :meth:`_Sequence._measure` turns them into measured rows."""

    t: float
    sid: int
    mount: tuple  # (x, y, yaw) in the car frame
    ego: tuple  # ego (x, y, cos yaw, sin yaw), global
    s_e: float  # ego road arc length
    sp: np.ndarray  # sensor position, global
    sh: float  # sensor boresight, global
    v_s: np.ndarray  # true sensor velocity, global
    vx_o: float  # odometry row's vx / yaw_rate, used for the compensation
    w_o: float
    pos: np.ndarray  # objects (M, 2), (M,), (M, 2), (M,) at t
    head: np.ndarray
    vel: np.ndarray
    act: np.ndarray
    P: list = field(default_factory=list)
    V: list = field(default_factory=list)
    RCS: list = field(default_factory=list)
    LAB: list = field(default_factory=list)
    TRK: list = field(default_factory=list)

    def add(self, points, vel, rcs, labels, tracks) -> None:
        """Append true detections: positions (n, 2), velocities (n, 2), RCS, raw labels, track ids."""
        for lst, x in zip((self.P, self.V, self.RCS, self.LAB, self.TRK), (points, vel, rcs, labels, tracks)):
            lst.append(x)

    def add_static(self, points, vel, rcs) -> None:
        """Append detections labelled static, with no track (the static world, ghosts, clutter)."""
        n = len(points)
        self.add(points, vel, rcs, np.full(n, STATIC), np.full(n, b"", dtype="S36"))


@dataclass
class _StaticView:
    """Static scatterers a sensor may see in one scan (facing it, in its field of view)."""

    xy: np.ndarray
    rcs: np.ndarray  # base RCS
    r: np.ndarray
    az: np.ndarray
    solid: np.ndarray
    omni: np.ndarray
    cos_inc: np.ndarray


@dataclass
class _ObjectView:
    """Box scatterers of the candidate moving objects in one scan: (C,) objects x (C, _TPL)."""

    cand: np.ndarray  # object indices
    gp: np.ndarray  # scatterer positions / normals, global
    gn: np.ndarray
    rel: np.ndarray  # scatterer - sensor
    r: np.ndarray
    az: np.ndarray
    facing: np.ndarray
    infov: np.ndarray


@dataclass
class _Occlusion:
    buf: np.ndarray  # nearest solid range per azimuth bin
    bin_mv: np.ndarray | None  # bin of each object scatterer
    hidden_st: np.ndarray  # static scatterers hidden


# ----------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------
def sequence_plan(n: int) -> list[tuple[int, str]]:
    """``(sequence number, category)`` for ``n`` sequences: about 1/6 ``validation``
    sequences among the paper's val numbers (6, 42, 58, ...), about 1/6 other
    ``validation`` ones (the test split), the rest ``train``."""
    if n < 1:
        raise ValueError(f"sequences must be >= 1, got {n}")
    n_val = min(len(VAL_SEQUENCES), max(1, round(n / 6))) if n >= 2 else 0
    n_test = max(1, round(n / 6)) if n >= 3 else 0
    val = list(VAL_SEQUENCES[:n_val])
    test_pool = [13, 25, 71, 104, 137, 150, 9, 33, 47, 88, 116, 144, 3, 19, 64, 77, 93, 128, 141, 155]
    test = [k for k in test_pool if k not in val][:n_test]
    used = set(val) | set(test)
    k = 1
    train = []
    while len(train) < n - len(val) - len(test):
        if k not in used and k not in VAL_SEQUENCES:
            train.append(k)
        k += 1
    plan = [(k, "train") for k in train] + [(k, "validation") for k in val + test]
    return sorted(plan)


def placeholder_image() -> bytes:
    """A small JPEG (64 x 48, a grey gradient) that stands in for every camera image."""
    from PIL import Image  # Pillow comes with matplotlib

    ramp = np.linspace(40, 200, 64, dtype=np.uint8)
    pixels = np.repeat(np.broadcast_to(ramp, (48, 64))[..., None], 3, axis=2)
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels)).save(buf, format="JPEG", quality=70)
    return buf.getvalue()


def _write_camera(seq_dir: Path, timestamps, image: bytes) -> list[str]:
    """Placeholder camera images ``camera/<timestamp>.jpg``, one per ``SCANS_PER_IMAGE``
    scans (one sensor cycle, ~13.5 Hz) at the time of the first; returns each scan's
    ``image_name``: the latest image taken at or before it (the official tools open
    the image of every scene they show)."""
    names = [f"{timestamps[j - j % SCANS_PER_IMAGE]}.jpg" for j in range(len(timestamps))]
    for n in dict.fromkeys(names):
        with atomic_path(seq_dir / "camera" / n) as tmp:
            tmp.write_bytes(image)
    return names


def _write_sequence(args):
    out_dir, number, category, seed_seq, duration, scenario, image, effects = args
    rng = np.random.default_rng(seed_seq)
    seq = _Sequence(rng, number, category, duration, scenario, effects)
    radar, odo, scans, t_odo_rows = seq.simulate(DEFAULT_MOUNTINGS)
    t0_us = 1_600_000_000_000_000 + number * 10_000_000_000
    scan_us = t0_us + np.round(np.array([s[0] for s in scans]) * 1e6).astype(np.int64)
    odo["timestamp"] = t0_us + np.round(t_odo_rows * 1e6).astype(np.int64)
    lens = np.array([s[3] - s[2] for s in scans], dtype=np.int64)
    radar["timestamp"] = np.repeat(scan_us, lens)
    name = f"sequence_{number}"
    d = Path(out_dir) / name
    d.mkdir(parents=True, exist_ok=True)
    import h5py

    with atomic_path(d / "radar_data.h5") as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("radar_data", data=radar)
        f.create_dataset("odometry", data=odo)
    sensors = np.array([s[1] for s in scans])
    scenes = {}
    last_of = {}
    prev_same = [None] * len(scans)
    for j, s in enumerate(sensors):
        prev_same[j] = last_of.get(int(s))
        last_of[int(s)] = j
    next_same = [None] * len(scans)
    for j, p in enumerate(prev_same):
        if p is not None:
            next_same[p] = j
    ts = [int(x) for x in scan_us]
    images = _write_camera(d, ts, image)  # before scenes.json, which names them
    for j, (t, sid, a, b, k) in enumerate(scans):
        scenes[str(ts[j])] = {
            "sensor_id": int(sid),
            "prev_timestamp": ts[j - 1] if j > 0 else None,
            "next_timestamp": ts[j + 1] if j + 1 < len(ts) else None,
            "prev_timestamp_same_sensor": ts[prev_same[j]] if prev_same[j] is not None else None,
            "next_timestamp_same_sensor": ts[next_same[j]] if next_same[j] is not None else None,
            "odometry_timestamp": int(odo["timestamp"][k]),
            "odometry_index": int(k),
            "image_name": images[j],
            "radar_indices": [int(a), int(b)],
        }
    atomic_write_text(d / "scenes.json", json.dumps({"sequence_name": name, "category": category,
                                                     "first_timestamp": ts[0], "last_timestamp": ts[-1],
                                                     "scenes": scenes}))
    length = (ts[-1] - ts[0]) / 1e6
    lab = radar["label_id"]
    return name, {"category": category, "n_scenes": len(scans), "length": round(length, 3),
                  "sensors": [1, 2, 3, 4]}, {"rows": len(radar), "scenario": scenario,
                                             "label_counts": np.bincount(lab, minlength=12).tolist()}


# written last by :func:`generate` into ``<out_dir>/data``: the settings that made the tree
GENERATION_RECORD = "synthetic.json"


def generation_settings(sequences: int, seed: int, duration: float | None = None,
                        effects: Effects | None = None) -> dict:
    """The settings :func:`generate` records in ``data/synthetic.json`` (compare with
    :func:`read_generation_settings` to tell whether a tree on disk was made with them)."""
    effects = Effects() if effects is None else effects
    return {"generator": "grt.data.synthetic", "sequences": int(sequences), "seed": int(seed),
            "duration": None if duration is None else float(duration), "effects": asdict(effects)}


def read_generation_settings(out_dir) -> dict | None:
    """The settings recorded by :func:`generate` under ``out_dir``, or ``None`` when there is no
    readable record (a tree made before the record existed, or one that is not synthetic)."""
    try:
        d = json.loads((Path(out_dir) / "data" / GENERATION_RECORD).read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def generate(out_dir, sequences: int = 12, seed: int = 0, *, duration: float | None = None,
             workers: int | None = None, effects: Effects | None = None, verbose: bool = False,
             overwrite: bool = False) -> Path:
    """Write a synthetic RadarScenes tree under ``<out_dir>/data`` and return ``Path(out_dir)``.

    Args:
        out_dir: top folder (created).
        sequences: number of sequences (split plan: :func:`sequence_plan`).
        seed: everything is deterministic per seed (and independent of ``workers``).
        duration: seconds per sequence; default: drawn per sequence in 20-30 s.
        workers: processes used (default: ``min(2, cpu count)``).
        effects: the radar effects to simulate (default :class:`Effects`: all of them).
        overwrite: write over a data set that this generator did not make (``data/sequences.json``
            without ``data/synthetic.json``; refused otherwise, since that may be the real one).
            A tree this generator made is always written over.
    """
    effects = Effects() if effects is None else effects
    if not isinstance(effects, Effects):
        raise TypeError(f"effects must be a grt.data.synthetic.Effects, got {type(effects).__name__}")
    counts = [("sequences", sequences, 1), ("seed", seed, 0)]
    counts += [("workers", workers, 1)] if workers is not None else []  # None: the default
    for name, value, low in counts:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if duration is not None and not 1.0 <= duration <= 3600:
        raise ValueError(f"duration must be in [1, 3600] seconds, got {duration}")
    out = Path(out_dir)
    data = out / "data"
    if (data / "sequences.json").exists() and read_generation_settings(out) is None and not overwrite:
        raise FileExistsError(f"out_dir={str(out)!r}: {data} holds a data set that grt.data.synthetic did not "
                              f"make (no {GENERATION_RECORD}); choose another folder, or write over it with "
                              f"overwrite=True (grt synth --overwrite)")
    data.mkdir(parents=True, exist_ok=True)
    plan = sequence_plan(sequences)
    root = np.random.SeedSequence(seed)
    children = root.spawn(len(plan))
    meta_rng = np.random.default_rng([seed, 7919])
    jobs = []
    image = placeholder_image()
    start = {c: int(meta_rng.integers(len(_SCENARIOS))) for c in ("train", "validation")}
    count = {"train": 0, "validation": 0}
    for (number, cat), child in zip(plan, children):
        # scenarios in turn within each category (so that small sets are varied), starting at random
        scenario = _SCENARIOS[(start[cat] + count[cat]) % len(_SCENARIOS)]
        count[cat] += 1
        dur = duration if duration is not None else float(meta_rng.uniform(20, 30))
        jobs.append((data, number, cat, child, dur, str(scenario), image, effects))
    workers = workers or min(2, os.cpu_count() or 1)
    t0 = time.time()
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(workers) as ex:
            results = list(ex.map(_write_sequence, jobs))
    else:
        results = [_write_sequence(j) for j in jobs]
    seqs = {name: m for name, m, _ in results}
    atomic_write_text(data / "sequences.json", json.dumps({"n_sequences": len(seqs), "sequences": seqs}, indent=1))
    atomic_write_text(data / "sensors.json", json.dumps(
        {f"radar_{k}": {"id": k, "x": v[0], "y": v[1], "yaw": v[2]} for k, v in DEFAULT_MOUNTINGS.items()}, indent=1))
    atomic_write_text(data / GENERATION_RECORD, json.dumps(
        generation_settings(sequences, seed, duration, effects), indent=1))
    if verbose:
        rows = sum(r["rows"] for _, _, r in results)
        counts = np.sum([r["label_counts"] for _, _, r in results], axis=0)
        print(f"wrote {len(seqs)} sequences, {rows} detections to {data} in {time.time() - t0:.1f} s")
        print("raw label counts:", counts.tolist())
        print("scenarios:", [(n, r["scenario"]) for n, _, r in results])
    return out


# ----------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``grt synth`` options to ``parser``."""
    parser.add_argument("--out", required=True, help="output folder (data/ is written inside)")
    parser.add_argument("--sequences", type=int_in(1), default=12, help="number of sequences (default 12)")
    parser.add_argument("--seed", type=int_in(0), default=0, help="random seed (default 0)")
    parser.add_argument("--duration", type=float, default=None,
                        help="seconds per sequence (default: 20-30 s drawn per sequence)")
    parser.add_argument("--workers", type=int_in(1), default=None, help="processes (default min(2, cores))")
    parser.add_argument("--overwrite", action="store_true",
                        help="write over a data set in --out that grt synth did not make (refused without it; "
                             "one it made is always written over)")
    parser.add_argument("--plot", action="store_true",
                        help="also render a bird's-eye view of one cloud to <out>/synth_cloud.png")
    return add_effect_arguments(parser)


def add_effect_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--no-effect NAME`` (repeatable) to ``parser``; read it with :func:`effects_from_args`."""
    parser.add_argument("--no-effect", action="append", choices=EFFECTS, default=[], metavar="NAME",
                        help=f"switch a radar effect off (repeatable): {', '.join(EFFECTS)} (default: all on)")
    return parser


def effects_from_args(args) -> Effects:
    """The :class:`Effects` that parsed ``--no-effect`` options select."""
    return Effects.without(args.no_effect)


def run(args) -> Path:
    """Run ``grt synth`` with parsed ``args`` (see :func:`add_arguments`)."""
    out = generate(args.out, sequences=args.sequences, seed=args.seed, duration=args.duration,
                   workers=args.workers, effects=effects_from_args(args), verbose=True,
                   overwrite=getattr(args, "overwrite", False))
    if getattr(args, "plot", False):
        path = plot_example(out)
        print(f"plot: {path}")
    return out


def plot_example(root, path=None, index=None) -> Path:
    """Render one cloud of the data set at ``root`` (default: a busy one of the
    first sequence) to ``path`` (default ``<root>/synth_cloud.png``)."""
    import warnings

    from .labels import STATIC
    from .plot import plot_cloud
    from .radarscenes import DataWarning, RadarScenes

    with warnings.catch_warnings():  # the first scans of each sequence precede the odometry: expected
        warnings.simplefilter("ignore", DataWarning)
        ds = RadarScenes(root, split="all", progress=False)
    if index is None:
        best, index = -1, 0
        for i in range(0, min(len(ds), 400), 5):
            it = ds.load(i)
            n_mov = int(((it["labels"] != STATIC) & (it["labels"] >= 0)).sum())
            score = len(np.unique(it["labels"])) * 100 + n_mov
            if score > best:
                best, index = score, i
    it = ds.load(index)
    path = Path(path) if path is not None else Path(root) / "synth_cloud.png"
    plot_cloud(it["points"], it["labels"], path, title=f"{it['sequence']} t={it['timestamp']} "
                                                        f"({len(it['points'])} points)",
               velocity=it["features"][:, ds.features.index("v")] if "v" in ds.features else None)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m grt.data.synthetic", description=__doc__.splitlines()[0])
    add_arguments(parser)
    run(parser.parse_args(argv))


if __name__ == "__main__":
    main()
