"""Per-tet material fields inside an attack's bounds, and their normalised parameterisation.

A ``MaterialField`` holds per-tet float64 arrays of shape (T,): Young's modulus E [Pa],
Poisson ratio nu [-], density rho [kg/m^3], occupancy alpha [-] (SIMP: stiffness and viscosity x
alpha^3, density x alpha, so a tet's mass is rho * alpha * V) and, optionally, the damping's
viscosity [Pa s] (None: the body keeps its reference's). ``MaterialBounds`` holds the box each
field must stay in (DESIGN §8). The attack and the Gymnasium environment act in a normalised
space: x in [-1, 1] per tet and field, log scale for E (and for the viscosity when its lower
bound is positive), linear otherwise; columns are E, nu, rho, then alpha where it is optimised
(else alpha is 1 everywhere), then viscosity where the bounds give it a range. The viscosity
does not enter the mass, so it is moment-neutral by construction.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1
"""version of the ``.npz`` layout written by ``MaterialField.save``"""

FIELD_NAMES = ("E", "nu", "rho", "alpha")
"""the fields every MaterialField has"""
ALL_FIELDS = FIELD_NAMES + ("viscosity",)
_UNITS = {"E": "Pa", "nu": "", "rho": "kg/m^3", "alpha": "", "viscosity": "Pa s"}


@dataclass(frozen=True)
class MaterialBounds:
    """The box an adversarial material field must stay in (paper defaults, DESIGN §8)."""

    E_min: float = 2.5e9
    """lowest Young's modulus [Pa] (perceptually rigid: >= 2.5 GPa)"""
    E_max: float = 6.5e11
    """highest Young's modulus [Pa]"""
    nu_min: float = 0.2
    """lowest Poisson ratio [-]"""
    nu_max: float = 0.4
    """highest Poisson ratio [-]"""
    rho_min: float = 800.0
    """lowest density [kg/m^3]"""
    rho_max: float = 11300.0
    """highest density [kg/m^3]"""
    alpha_min: float = 1e-3
    """lowest occupancy [-] (the highest is 1); only used when ``optimise_alpha``"""
    optimise_alpha: bool = True
    """whether occupancy is a free field; if False alpha is 1 in every tet"""
    viscosity_min: float = 0.0
    """lowest damping viscosity [Pa s]"""
    viscosity_max: float = 0.0
    """highest damping viscosity [Pa s]; equal to ``viscosity_min`` (default 0, 0): the viscosity
    is not a field of the attack (every tet keeps the reference's)"""

    def __post_init__(self):
        for name in ("E_min", "E_max", "nu_min", "nu_max", "rho_min", "rho_max", "alpha_min", "viscosity_min",
                     "viscosity_max"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(float(v)):
                raise ValueError(f"MaterialBounds.{name}: expected a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not isinstance(self.optimise_alpha, (bool, np.bool_)):
            raise ValueError(f"MaterialBounds.optimise_alpha: expected a bool, got {self.optimise_alpha!r}")
        object.__setattr__(self, "optimise_alpha", bool(self.optimise_alpha))
        checks = (
            ("E", 0.0 < self.E_min < self.E_max, "0 < E_min < E_max [Pa]"),
            ("nu", -1.0 < self.nu_min < self.nu_max < 0.5, "-1 < nu_min < nu_max < 0.5"),
            ("rho", 0.0 < self.rho_min < self.rho_max, "0 < rho_min < rho_max [kg/m^3]"),
            ("alpha", 0.0 < self.alpha_min < 1.0, "0 < alpha_min < 1"),
            ("viscosity", 0.0 <= self.viscosity_min <= self.viscosity_max, "0 <= viscosity_min <= viscosity_max [Pa s]"),
        )
        for field, ok, rule in checks:
            if not ok:
                lo, hi = self.range(field) if field != "alpha" else (self.alpha_min, 1.0)
                raise ValueError(f"MaterialBounds.{field}: got [{lo:g}, {hi:g}], allowed: {rule}")

    def range(self, field: str) -> tuple[float, float]:
        """(lowest, highest) allowed value of ``field`` ('E', 'nu', 'rho', 'alpha' or 'viscosity')."""
        if field == "alpha":
            return (self.alpha_min, 1.0) if self.optimise_alpha else (1.0, 1.0)
        if field not in ALL_FIELDS:
            raise ValueError(f"MaterialBounds.range: unknown field {field!r} (allowed: {ALL_FIELDS})")
        return getattr(self, f"{field}_min"), getattr(self, f"{field}_max")

    @property
    def optimise_viscosity(self) -> bool:
        """whether the damping viscosity is a field of the attack (its bounds give it a range)"""
        return self.viscosity_max > self.viscosity_min

    @property
    def num_fields(self) -> int:
        """F, the number of normalised columns: 3, plus alpha where optimised, plus the viscosity."""
        return len(self.field_names)

    @property
    def field_names(self) -> tuple[str, ...]:
        """names of the normalised columns, in order"""
        return (FIELD_NAMES[: 4 if self.optimise_alpha else 3]
                + (("viscosity",) if self.optimise_viscosity else ()))

    def as_array(self) -> np.ndarray:
        """float64: E_min, E_max, nu_min, nu_max, rho_min, rho_max, alpha_min, optimise_alpha (8,),
        then viscosity_min, viscosity_max where the viscosity is a field (10,)"""
        a = [self.E_min, self.E_max, self.nu_min, self.nu_max, self.rho_min, self.rho_max, self.alpha_min,
             float(self.optimise_alpha)]
        if self.optimise_viscosity:
            a += [self.viscosity_min, self.viscosity_max]
        return np.array(a)

    @classmethod
    def from_array(cls, a) -> "MaterialBounds":
        a = np.asarray(a, dtype=np.float64)
        if a.shape not in ((8,), (10,)):
            raise ValueError(f"MaterialBounds.from_array: expected shape (8,) or (10,), got {a.shape}")
        if a[7] not in (0.0, 1.0):
            raise ValueError(f"MaterialBounds.optimise_alpha: expected 0 or 1, got {a[7]:g}")
        visc = dict(viscosity_min=float(a[8]), viscosity_max=float(a[9])) if a.shape == (10,) else {}
        return cls(*map(float, a[:7]), optimise_alpha=bool(a[7]), **visc)


def _check_array(name: str, a, num_tets: int | None) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 1 or (num_tets is not None and a.shape != (num_tets,)):
        want = f"({num_tets},)" if num_tets is not None else "(T,)"
        raise ValueError(f"MaterialField.{name}: expected shape {want} (one value per tet), got {a.shape}")
    if not np.isfinite(a).all():
        i = int(np.flatnonzero(~np.isfinite(a))[0])
        raise ValueError(f"MaterialField.{name}: contains NaN or Inf (first: tet {i}; allowed: finite values)")
    return a


@dataclass
class MaterialField:
    """Per-tet material of one body. Arrays are float64, shape (T,), one value per tet."""

    E: np.ndarray
    """Young's modulus [Pa], shape (T,)"""
    nu: np.ndarray
    """Poisson ratio [-], shape (T,)"""
    rho: np.ndarray
    """density [kg/m^3], shape (T,)"""
    alpha: np.ndarray
    """occupancy [-] in (0, 1], shape (T,)"""
    viscosity: np.ndarray | None = None
    """damping viscosity [Pa s] >= 0, shape (T,); None: the body keeps its reference's"""

    def __post_init__(self):
        self.E = _check_array("E", self.E, None)
        T = self.E.shape[0]
        self.nu = _check_array("nu", self.nu, T)
        self.rho = _check_array("rho", self.rho, T)
        self.alpha = _check_array("alpha", self.alpha, T)
        if self.viscosity is not None:
            self.viscosity = _check_array("viscosity", self.viscosity, T)

    @property
    def num_tets(self) -> int:
        return int(self.E.shape[0])

    def copy(self) -> "MaterialField":
        return MaterialField(self.E.copy(), self.nu.copy(), self.rho.copy(), self.alpha.copy(),
                             None if self.viscosity is None else self.viscosity.copy())

    @classmethod
    def uniform(cls, num_tets: int, E: float, nu: float, rho: float, alpha: float = 1.0,
                viscosity: float | None = None) -> "MaterialField":
        """The same material in each of ``num_tets`` tets (E [Pa], nu [-], rho [kg/m^3], alpha [-],
        viscosity [Pa s] or None)."""
        if int(num_tets) < 1:
            raise ValueError(f"MaterialField.uniform: num_tets must be >= 1, got {num_tets}")
        f = lambda v: np.full(int(num_tets), float(v))
        return cls(f(E), f(nu), f(rho), f(alpha), None if viscosity is None else f(viscosity))

    @classmethod
    def random(cls, num_tets: int, bounds: MaterialBounds, seed=None) -> "MaterialField":
        """A field drawn uniformly in the normalised space of ``bounds`` (``seed``: int or Generator)."""
        rng = np.random.default_rng(seed)
        x = rng.uniform(-1.0, 1.0, size=(int(num_tets), bounds.num_fields))
        return cls.from_normalised(x, bounds)

    def validate(self, bounds: MaterialBounds, *, num_tets: int | None = None, name: str = "material") -> None:
        """Raise ValueError naming the field, the allowed range and the first tet outside it (the
        viscosity is checked where the bounds make it a field, and a field must then have one)."""
        names = FIELD_NAMES + (("viscosity",) if bounds.optimise_viscosity else ())
        if bounds.optimise_viscosity and self.viscosity is None:
            raise ValueError(f"{name}.viscosity: missing (the bounds make the viscosity a field:"
                             f" [{bounds.viscosity_min:g}, {bounds.viscosity_max:g}] Pa s)")
        if self.viscosity is not None and (self.viscosity < 0).any():
            i = int(np.flatnonzero(self.viscosity < 0)[0])
            raise ValueError(f"{name}.viscosity: negative (first: tet {i}, value {self.viscosity[i]:.17g};"
                             " allowed: [0, inf) Pa s)")
        for field in names:
            a = _check_array(field, getattr(self, field), num_tets if num_tets is not None else self.num_tets)
            lo, hi = bounds.range(field)
            bad = (a < lo) | (a > hi)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                unit = f" {_UNITS[field]}" if _UNITS[field] else ""
                rng = f"[{lo:g}, {hi:g}]{unit}" if lo != hi else f"exactly {lo:g} (alpha is not optimised)"
                raise ValueError(
                    f"{name}.{field}: {int(bad.sum())} values outside the allowed range {rng}"
                    f" (first: tet {i}, value {a[i]:.17g})"
                )

    def per_tet_mass(self, volumes) -> np.ndarray:
        """Mass of each tet [kg], shape (T,): rho * alpha * V with ``volumes`` V [m^3], shape (T,)."""
        V = _check_array("volumes", volumes, self.num_tets)
        return self.rho * self.alpha * V

    # --- normalised parameterisation -------------------------------------------------------
    def to_normalised(self, bounds: MaterialBounds) -> np.ndarray:
        """(T, F) float64 in [-1, 1]: columns E (log scale), nu, rho, alpha (if optimised)."""
        self.validate(bounds)
        cols = []
        for field in bounds.field_names:
            lo, hi = bounds.range(field)
            a = getattr(self, field)
            if _log_scale(field, lo):
                t = (np.log(a) - math.log(lo)) / (math.log(hi) - math.log(lo))
            else:
                t = (a - lo) / (hi - lo)
            cols.append(np.clip(2.0 * t - 1.0, -1.0, 1.0))  # clip only absorbs rounding: a is in bounds
        return np.stack(cols, axis=1)

    @classmethod
    def from_normalised(cls, x, bounds: MaterialBounds) -> "MaterialField":
        """Inverse of ``to_normalised``. ``x``: (T, F) in [-1, 1]; anything outside raises."""
        x = _check_normalised(np.asarray(x, dtype=np.float64), bounds)
        vals = {}
        for j, field in enumerate(bounds.field_names):
            lo, hi = bounds.range(field)
            vals[field] = _from_unit(0.5 * (x[:, j] + 1.0), field, lo, hi, np)
        if not bounds.optimise_alpha:
            vals["alpha"] = np.ones(x.shape[0])
        return cls(**vals)

    # --- files -------------------------------------------------------------------------------
    def save(self, path: str | Path, bounds: MaterialBounds | None = None) -> None:
        """Write an ``.npz`` (E, nu, rho, alpha, format_version and, if given, the bounds), atomically
        (``rbadv.recording.atomic.savez``: a crash leaves the old file or the whole new one)."""
        from rbadv.recording.atomic import savez

        if bounds is not None:
            self.validate(bounds)
        arrays = dict(E=self.E, nu=self.nu, rho=self.rho, alpha=self.alpha,
                      format_version=np.array(FORMAT_VERSION))
        if self.viscosity is not None:
            arrays["viscosity"] = self.viscosity
        if bounds is not None:
            arrays["bounds"] = bounds.as_array()
        savez(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "MaterialField":
        """Read a field written by ``save`` (checked against its stored bounds, if any)."""
        return load_material(path)[0]


def load_material(path: str | Path) -> tuple[MaterialField, MaterialBounds | None]:
    """Read an ``.npz`` written by ``MaterialField.save``: (field, bounds or None). Anything else
    (a missing file, a ``.npy`` array, a text file, a damaged archive) raises ValueError naming
    the file and what is allowed."""
    import zipfile

    allowed = "allowed: a .npz material field written by MaterialField.save, e.g. an attack's best_field.npz"
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{path}: no such file ({allowed})")
    with open(p, "rb") as fh:
        magic = fh.read(6)
    if magic[:4] != b"PK\x03\x04" and magic != b"\x93NUMPY":
        raise ValueError(f"{path}: not a NumPy .npz archive ({allowed})")
    try:
        loaded = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz file ({type(exc).__name__}: {exc}) ({allowed})") from None
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        shape = getattr(loaded, "shape", None)
        raise ValueError(f"{path}: a single array of shape {shape} (a .npy file), not a material field ({allowed})")
    with loaded as z:
        keys = set(z.files)
        missing = {"format_version", *FIELD_NAMES} - keys
        if missing:
            raise ValueError(f"{path}: not a material field file (missing {sorted(missing)})")
        version = int(z["format_version"])
        if version != FORMAT_VERSION:
            raise ValueError(f"{path}: format_version {version} (allowed: {FORMAT_VERSION})")
        field = MaterialField(*(z[k] for k in FIELD_NAMES), z["viscosity"] if "viscosity" in keys else None)
        bounds = MaterialBounds.from_array(z["bounds"]) if "bounds" in keys else None
    if bounds is not None:
        field.validate(bounds, name=str(path))
    return field, bounds


def _log_scale(field: str, lo: float) -> bool:
    """E always, and the viscosity where its lower bound is positive, map on a log scale."""
    return field == "E" or (field == "viscosity" and lo > 0)


def _from_unit(t, field: str, lo: float, hi: float, xp, *, clip: bool = True):
    """Map t in [0, 1] onto [lo, hi] (geometric for E, linear otherwise); with ``clip`` the ends
    are exact (t = 0 -> lo, t = 1 -> hi) and rounding never leaves the bounds."""
    if _log_scale(field, lo):
        v = lo * xp.exp(t * math.log(hi / lo))
    else:
        v = (1.0 - t) * lo + t * hi
    if clip:
        v = xp.where(t >= 1.0, hi, xp.where(t <= 0.0, lo, v))
        v = xp.clip(v, lo, hi)
    return v


def _check_normalised(x, bounds: MaterialBounds, *, name: str = "x"):
    """Shape (T, F), finite, every entry in [-1, 1]; works on numpy arrays and torch tensors."""
    F = bounds.num_fields
    if x.ndim != 2 or x.shape[1] != F or x.shape[0] < 1:
        raise ValueError(f"{name}: expected shape (T, {F}) (columns {', '.join(bounds.field_names)}),"
                         f" got {tuple(x.shape)}")
    xn = x.detach().cpu().numpy() if hasattr(x, "detach") else x
    bad = ~(np.abs(xn) <= 1.0)  # NaN counts as bad
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(
            f"{name}: {int(bad.sum())} normalised values outside the allowed range [-1, 1]"
            f" (first: tet {i}, field {bounds.field_names[j]}, value {xn[i, j]:.17g})"
        )
    return x


def from_normalised_torch(x, bounds: MaterialBounds) -> dict:
    """Differentiable ``from_normalised``: ``x`` a (T, F) float64 torch tensor in [-1, 1].

    Returns {'E', 'nu', 'rho', 'alpha'} (and 'viscosity' where it is a field) of (T,) tensors whose
    gradients flow back to ``x``.
    Values are pulled into the bounds only against rounding, with the gradient of the unclipped
    map (straight-through), so a field at a bound still gets a gradient. Input outside [-1, 1]
    raises ValueError.
    """
    import torch

    if not isinstance(x, torch.Tensor):
        raise ValueError(f"x: expected a torch.Tensor, got {type(x).__name__}")
    if x.dtype != torch.float64:
        raise ValueError(f"x: expected dtype torch.float64, got {x.dtype}")
    _check_normalised(x, bounds)
    out = {}
    for j, field in enumerate(bounds.field_names):
        lo, hi = bounds.range(field)
        t = 0.5 * (x[:, j] + 1.0)
        v = _from_unit(t, field, lo, hi, torch, clip=False)
        exact = _from_unit(t.detach(), field, lo, hi, torch)
        out[field] = v + (exact - v.detach())  # values in bounds, gradient of the smooth map
    if not bounds.optimise_alpha:
        out["alpha"] = torch.ones(x.shape[0], dtype=torch.float64, device=x.device)
    return out
