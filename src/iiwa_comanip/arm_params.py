r"""Arm-parameter files (``config/arms/<arm>.toml``): an arm's identified gravity model.

Written by ``iiwa-comanip calibrate-arm`` (:mod:`iiwa_comanip.calib.arm`), read by
:meth:`iiwa_comanip.model.RobotModel.from_urdf` (``arm_params={arm: path}``), which applies them on
top of the URDF, and named in the robot config by ``robot.arms.<name>.arm_params``.

What is in it
-------------
At rest the arm's joint torques are linear in the first moments of its links:

.. math:: g(q) = Y(q)\,\varphi,\qquad \varphi = (m_i,\; m_i c_i)_{i=1..n}

with ``m_i`` the mass of the body moved by the arm's i-th joint ("link i"; link 0, the arm base,
moves with nothing) and ``c_i`` its centre of mass in that joint's frame
(:meth:`iiwa_comanip.model.ArmModel.gravity_regressor`). Only some combinations of ``φ`` change
``g`` at all (a mass is seen only through the moment it adds to the links before it; a first
moment along a vertical axis is never seen): the *base parameters* ``β = P φ`` (``p`` of them, 12
for an upright 7-axis arm). The file holds, for each base parameter, its ``combination`` (the
non-zero entries of its row of ``P``, named ``link<i>.m`` [kg] and ``link<i>.mx`` / ``.my`` /
``.mz`` [kg·m]), its identified ``value`` and ``std``; the constant torque offset of each joint's
sensor ``offsets_nm`` [Nm] with ``offsets_std_nm``; ``uncertainty.covariance``, the covariance of
``(β, offsets)`` (that order); a ``[condition]`` report of the identification; and ``[[check]]``
poses with the torques the identified model predicts there (offsets included).

Applying it (:meth:`~iiwa_comanip.model.ArmModel.apply_arm_params`): every base parameter leads with
a first moment, and the regressor of the first moments depends on the joints' rotations only (not on
the link offsets, which enter through the masses), so ``g(q) = Y_b(q) β + b`` is the identified
function of the joint angles whatever the URDF's link offsets. The loader regroups ``β`` for the
model it is loaded on (``P`` for that URDF, :func:`grouping`; the file's ``combination`` is what
``β`` meant in the URDF of the identification), changes the URDF's ``φ₀`` by the smallest change of
the first moments ``m_i c_i`` (masses kept) that gives ``P φ = β`` (the combinations the arm does
not see keep the URDF's values and do not matter for ``g``) and adds the sensors' offsets. It
refuses (``ModelError``) a model whose base parameters are not the file's (a mount of another
orientation: e.g. tilted, gravity then acts on A1) and one whose check torques differ (other joint
axes); the mount's position and its yaw do not matter.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
import tempfile
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from iiwa_comanip.errors import CalibrationError, ConfigError, not_utf8_detail

__all__ = ["BaseParam", "ArmParams", "param_names", "load_arm_params", "arm_params_text", "write_arm_params",
           "PARAM_KINDS", "grouping"]

PARAM_KINDS = ("m", "mx", "my", "mz")
"""Per link: mass [kg], then first moment ``m c`` along x, y, z of the joint frame [kg·m]."""

_NAME_RE = re.compile(r"^link([1-9][0-9]*)\.(m|mx|my|mz)$")


def param_names(n: int) -> tuple[str, ...]:
    """``("link1.m", "link1.mx", ..., "link<n>.mz")``: the order of ``φ`` (4 per link)."""
    return tuple(f"link{i}.{k}" for i in range(1, n + 1) for k in PARAM_KINDS)


@dataclass(frozen=True)
class BaseParam:
    """One identifiable combination ``β_k = Σ coefficient · φ_name`` [kg·m, or kg if it is a mass]."""

    name: str
    value: float
    std: float
    combination: dict[str, float]

    def row(self, n: int) -> np.ndarray:
        """(4n,) the row of ``P`` for an ``n``-joint arm."""
        names = param_names(n)
        r = np.zeros(len(names))
        for key, c in self.combination.items():
            r[names.index(key)] = c
        return r


@dataclass(frozen=True)
class ArmParams:
    """An arm-parameter file (module docstring). ``file``: where it was read from (None: not from a file)."""

    arm: str
    joints: tuple[str, ...]
    base: tuple[BaseParam, ...]
    offsets_nm: tuple[float, ...]
    offsets_std_nm: tuple[float, ...]
    covariance: np.ndarray
    check_q_rad: tuple[tuple[float, ...], ...]
    check_tau_nm: tuple[tuple[float, ...], ...]
    condition: dict[str, Any] = field(default_factory=dict)
    tool: str = "none"
    date: str = ""
    source: str = ""
    file: Path | None = None

    @property
    def n(self) -> int:
        """Number of joints."""
        return len(self.joints)

    def matrix(self) -> np.ndarray:
        """(p, 4n) ``P``: base parameters from ``φ``."""
        return np.array([b.row(self.n) for b in self.base]).reshape(len(self.base), 4 * self.n)

    def base_columns(self) -> list[int]:
        """Index in ``φ`` of each base parameter's leading term (its ``name``)."""
        names = param_names(self.n)
        return [names.index(b.name) for b in self.base]

    def values(self) -> np.ndarray:
        """(p,) identified ``β``."""
        return np.array([b.value for b in self.base], dtype=float)

    def where(self) -> str:
        return str(self.file) if self.file is not None else f"<arm params of {self.arm!r}>"


def grouping(Y: np.ndarray, n: int, base_columns: Sequence[int]) -> tuple[np.ndarray, float, float]:
    """``P`` (p, 4n) regrouping every column of the stacked regressor ``Y`` (k·n, 4n) on the base columns.

    ``Y_d = Y_b K`` by least squares (with the offsets' constant columns alongside, which must not be
    needed), so ``Y φ = Y_b (φ_b + K φ_d)``: ``P`` has ``I`` on the base columns and ``K`` elsewhere
    (rounded to 12 decimals: the coefficients are sums of link offsets). Returns ``(P, fit, offset_part)``:
    the relative residual of the regrouping (exact: ~1e-15) and the largest coefficient the constant
    columns took (a gravity column that acts like a sensor offset).
    """
    cols = list(base_columns)
    k = Y.shape[0] // n
    const = np.tile(np.eye(n), (k, 1))
    others = [j for j in range(Y.shape[1]) if j not in cols]
    A = np.hstack([Y[:, cols], const])
    K_full = np.linalg.lstsq(A, Y[:, others], rcond=None)[0] if others else np.zeros((A.shape[1], 0))
    K = np.round(K_full[:len(cols)], 12)
    y_norm = max(float(np.linalg.norm(Y)), 1e-12)
    fit = float(np.linalg.norm(Y[:, cols] @ K - Y[:, others])) / y_norm
    offset_part = float(np.max(np.abs(K_full[len(cols):]), initial=0.0))
    P = np.zeros((len(cols), Y.shape[1]))
    P[np.arange(len(cols)), cols] = 1.0
    P[:, others] = K
    return P, fit, offset_part


# ------------------------------------------------------------------------------------ loading
def _number(file: str, key: str, v: Any, *, lo: float = -math.inf, lo_open: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(file, key, v, "a finite number")
    if v < lo or (lo_open and v <= lo):
        raise ConfigError(file, key, v, f"{'>' if lo_open else '>='} {lo:g}")
    return float(v)


def _numbers(file: str, key: str, v: Any, n: int, *, lo: float = -math.inf) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise ConfigError(file, key, v, f"a list of {n} numbers")
    return tuple(_number(file, f"{key}[{i}]", x, lo=lo) for i, x in enumerate(v))


_KEYS = {"arm", "joints", "date", "source", "tool", "offsets_nm", "offsets_std_nm", "uncertainty", "condition",
         "base", "check"}


def load_arm_params(path: str | os.PathLike[str]) -> ArmParams:
    """Read and validate an arm-parameter file; every problem is a :class:`ConfigError` naming the file and key."""
    p = Path(path)
    f = str(p)
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f, "(file)", f, "an existing arm-parameter file", "file not found") from None
    except OSError as exc:
        raise ConfigError(f, "(file)", f, "a readable arm-parameter file", exc.strerror or str(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f, "(syntax)", p.name, "valid TOML", str(exc)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f, "(encoding)", p.name, "UTF-8 text", not_utf8_detail(exc)) from None
    for key in data:
        if key not in _KEYS:
            raise ConfigError(f, key, data[key], "a known key: " + ", ".join(sorted(_KEYS)))
    for key in ("arm", "joints", "base", "offsets_nm", "offsets_std_nm", "uncertainty", "check"):
        if key not in data:
            raise ConfigError(f, key, None, "missing (required)")
    arm = data["arm"]
    if not isinstance(arm, str) or not arm:
        raise ConfigError(f, "arm", arm, "the arm's name")
    joints = data["joints"]
    if not (isinstance(joints, list) and joints and all(isinstance(j, str) and j for j in joints)
            and len(set(joints)) == len(joints)):
        raise ConfigError(f, "joints", joints, "the arm's joint names, base to tip, no repeats")
    n = len(joints)
    names = param_names(n)
    rows = data["base"]
    if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) for r in rows):
        raise ConfigError(f, "base", rows, "one or more [[base]] tables")
    base = []
    for k, r in enumerate(rows):
        key = f"base[{k}]"
        for sub in r:
            if sub not in ("name", "value", "std", "combination", "unit"):
                raise ConfigError(f, f"{key}.{sub}", r[sub], "name, value, std, combination or unit")
        name = r.get("name")
        if not isinstance(name, str) or not name:
            raise ConfigError(f, f"{key}.name", name, "a name")
        comb = r.get("combination")
        if not isinstance(comb, dict) or not comb:
            raise ConfigError(f, f"{key}.combination", comb, "a table {link<i>.m|mx|my|mz = coefficient}")
        c = {}
        for pname, coef in comb.items():
            if pname not in names:
                raise ConfigError(f, f"{key}.combination", pname, f"a parameter of a {n}-joint arm: "
                                  f"link1..link{n} . m, mx, my, mz")
            c[pname] = _number(f, f"{key}.combination.{pname}", coef)
        if name not in names or abs(c.get(name, 0.0) - 1.0) > 1e-12:
            raise ConfigError(f, f"{key}.name", name, "the parameter this combination leads with (coefficient 1)")
        base.append(BaseParam(name, _number(f, f"{key}.value", r.get("value")),
                              _number(f, f"{key}.std", r.get("std"), lo=0.0), c))
    P = np.array([b.row(n) for b in base])
    if np.linalg.matrix_rank(P) != len(base):
        raise ConfigError(f, "base", [b.name for b in base], "linearly independent combinations")
    offsets = _numbers(f, "offsets_nm", data["offsets_nm"], n)
    offsets_std = _numbers(f, "offsets_std_nm", data["offsets_std_nm"], n, lo=0.0)
    m = len(base) + n
    unc = data["uncertainty"]
    if not isinstance(unc, dict) or set(unc) != {"covariance"}:
        raise ConfigError(f, "uncertainty", unc, "a table with the covariance matrix only")
    cov = unc["covariance"]
    if not (isinstance(cov, list) and len(cov) == m and all(isinstance(r, list) and len(r) == m for r in cov)):
        raise ConfigError(f, "uncertainty.covariance", "<matrix>", f"a {m} x {m} matrix (base parameters, then "
                          "offsets)")
    C = np.array([[_number(f, f"uncertainty.covariance[{i}][{j}]", v) for j, v in enumerate(r)]
                  for i, r in enumerate(cov)])
    if not np.allclose(C, C.T, rtol=1e-9, atol=1e-15) or np.any(np.diag(C) < 0):
        raise ConfigError(f, "uncertainty.covariance", "<matrix>", "a symmetric matrix with a non-negative diagonal")
    checks = data["check"]
    if not isinstance(checks, list) or not checks or not all(isinstance(r, dict) for r in checks):
        raise ConfigError(f, "check", checks, "one or more [[check]] tables (q_rad, tau_nm)")
    cq, ct = [], []
    for k, r in enumerate(checks):
        for sub in r:
            if sub not in ("q_rad", "tau_nm"):
                raise ConfigError(f, f"check[{k}].{sub}", r[sub], "q_rad or tau_nm")
        cq.append(_numbers(f, f"check[{k}].q_rad", r.get("q_rad"), n))
        ct.append(_numbers(f, f"check[{k}].tau_nm", r.get("tau_nm"), n))
    cond = data.get("condition", {})
    if not isinstance(cond, dict):
        raise ConfigError(f, "condition", cond, "a table")
    text: dict[str, str] = {}
    for key in ("tool", "date", "source"):
        v = data.get(key, "none" if key == "tool" else "")
        if isinstance(v, (_dt.date, _dt.datetime)):
            v = v.isoformat()
        if not isinstance(v, str):
            raise ConfigError(f, key, v, "a string")
        text[key] = v
    return ArmParams(arm=arm, joints=tuple(joints), base=tuple(base), offsets_nm=offsets, offsets_std_nm=offsets_std,
                     covariance=C, check_q_rad=tuple(cq), check_tau_nm=tuple(ct), condition=dict(cond),
                     tool=text["tool"], date=text["date"], source=text["source"], file=p)


# ------------------------------------------------------------------------------------ writing
def arm_params_text(params: ArmParams, *, comment: str = "") -> str:
    """The file as TOML text (floats written exactly, so the check torques survive the round trip)."""
    import tomli_w

    head = [f"# Gravity model of the {params.arm} arm, identified by `iiwa-comanip calibrate-arm`; read by",
            "# iiwa_comanip.model.RobotModel.from_urdf(arm_params=...) on top of the URDF (see",
            "# iiwa_comanip/arm_params.py). Name it in robot.arms.<arm>.arm_params of the robot config."]
    if comment:
        head += [f"# {line}" if line else "#" for line in comment.splitlines()]
    data: dict[str, Any] = {
        "arm": params.arm,
        "joints": list(params.joints),
        "date": params.date,
        "source": params.source,
        "tool": params.tool,
        "offsets_nm": [float(v) for v in params.offsets_nm],
        "offsets_std_nm": [float(v) for v in params.offsets_std_nm],
        "condition": params.condition,
        "base": [{"name": b.name, "unit": "kg" if b.name.endswith(".m") else "kg*m", "value": float(b.value),
                  "std": float(b.std), "combination": {k: float(v) for k, v in b.combination.items()}}
                 for b in params.base],
        "check": [{"q_rad": [float(v) for v in q], "tau_nm": [float(v) for v in t]}
                  for q, t in zip(params.check_q_rad, params.check_tau_nm)],
    }
    # the covariance last, one row per line (floats as repr: exact and valid TOML)
    rows = ",\n".join("  [" + ", ".join(repr(float(v)) for v in row) + "]" for row in np.asarray(params.covariance))
    cov = ("\n[uncertainty]\n# covariance of (base parameters in the order above, then the offsets A1..An)\n"
           f"covariance = [\n{rows},\n]\n")
    return "\n".join(head) + "\n" + tomli_w.dumps(data) + cov


def write_arm_params(path: str | os.PathLike[str], params: ArmParams, *, force: bool = False,
                     comment: str = "") -> Path:
    """Write the file atomically; refuses (:class:`CalibrationError`) to overwrite unless ``force``."""
    p = Path(path)
    if p.exists() and not force:
        raise CalibrationError(f"{p}: exists; use --force to overwrite")
    text = arm_params_text(params, comment=comment)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, p)
    except OSError as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise CalibrationError(f"{p}: cannot write the arm-parameter file: {exc}") from exc
    return p
