"""Palettes: the real materials an adversarial object may be built from (palettes/*.toml).

A palette lists solid materials (name, E [Pa], nu, rho [kg/m^3], viscosity [Pa s], datasheet
source) and says whether each may be printed with a sparse infill. Infill is the continuous
fabrication knob that keeps the ten moments exact after the discrete assignment: a tet of
material s at infill fraction phi in [infill_min, 1] has rho* = phi rho_s and, by Gibson &
Ashby's scaling for cellular solids (Cellular Solids, 2nd ed. 1997, ch. 5: E*/E_s = C phi^n, with
C = 1 and n = 2 for bending-dominated cells), E* = C phi^n E_s; the viscosity scales as E (it is a
Kelvin-Voigt modulus) and nu* = nu_s. A material without infill is solid (phi = 1). Void is the
empty cell of the assignment: air (rho 1.2 kg/m^3), simulated as the SIMP void (occupancy
``VOID_ALPHA``), so the simulated object and the printed one (its cavities full of air) have the
same mass distribution.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PALETTES_DIR = Path(__file__).resolve().parents[2] / "palettes"
"""the shipped palettes (``load_palette("name")`` reads palettes/name.toml)"""
AIR_DENSITY = 1.2
"""density of what fills a void [kg/m^3] (air at 20 degC)"""
VOID_ALPHA = 1e-3
"""the simulator's occupancy of a void tet (the SIMP void of the continuous attack's default bounds)"""
VOID_E = 2.5e9
"""Young's modulus [Pa] a void tet is simulated with, times VOID_ALPHA^3 (2.5 Pa): nothing"""
VOID_NU = 0.3


@dataclass(frozen=True)
class PaletteMaterial:
    """One real material of a palette."""

    name: str
    E: float
    """Young's modulus of the solid [Pa]"""
    nu: float
    """Poisson ratio [-]"""
    rho: float
    """density of the solid [kg/m^3]"""
    viscosity: float = 0.0
    """Kelvin-Voigt viscosity of the solid [Pa s] (0: elastic)"""
    infill: bool = False
    """whether it may be printed sparse (infill fraction in [Palette.infill_min, 1]); else solid"""
    source: str = ""
    """where E, nu, rho and the viscosity come from"""


@dataclass(frozen=True)
class Palette:
    """The materials an assignment may use, the infill model, and void."""

    name: str
    materials: tuple[PaletteMaterial, ...]
    infill_min: float = 1.0
    """lowest printable infill fraction [-] (1: no infill)"""
    infill_exponent: float = 2.0
    """n of E* = C phi^n E_s"""
    infill_coefficient: float = 1.0
    """C of E* = C phi^n E_s"""
    void: bool = True
    """whether a tet may be left empty (air)"""
    source: str = ""
    """where the infill model comes from"""

    def __post_init__(self):
        where = f"palette {self.name}"
        if not self.materials:
            raise ValueError(f"{where}: materials: none given (allowed: one or more [[material]] tables)")
        names = [m.name for m in self.materials]
        if len(set(names)) != len(names) or "void" in names:
            raise ValueError(f"{where}: materials: names must be unique and not 'void' (got {names})")
        for i, m in enumerate(self.materials):
            for key, ok, rule in (("E", m.E > 0, "(0, inf) Pa"), ("nu", -1.0 < m.nu < 0.5, "(-1, 0.5)"),
                                  ("rho", m.rho > 0, "(0, inf) kg/m^3"), ("viscosity", m.viscosity >= 0, "[0, inf) Pa s")):
                v = getattr(m, key)
                if not (isinstance(v, (int, float)) and math.isfinite(v) and ok):
                    raise ValueError(f"{where}: material[{i}] ({m.name}).{key}: got {v!r} (allowed: {rule})")
        if not (0.0 < self.infill_min <= 1.0):
            raise ValueError(f"{where}: infill_min: got {self.infill_min!r} (allowed: (0, 1])")
        if not (self.infill_exponent >= 1.0 and self.infill_coefficient > 0):
            raise ValueError(f"{where}: infill: exponent {self.infill_exponent!r} and coefficient"
                             f" {self.infill_coefficient!r} (allowed: exponent >= 1, coefficient > 0)")

    @property
    def names(self) -> tuple[str, ...]:
        """the solid materials' names, then 'void' where allowed (the assignment's indices)"""
        return tuple(m.name for m in self.materials) + (("void",) if self.void else ())

    def infill_range(self, k: int) -> tuple[float, float]:
        """(lowest, highest) infill fraction of material ``k``"""
        return (self.infill_min, 1.0) if self.materials[k].infill else (1.0, 1.0)

    def effective(self, index: np.ndarray, phi: np.ndarray) -> dict[str, np.ndarray]:
        """Per-tet E, nu, rho, viscosity of material ``index`` (T,) at infill ``phi`` (T,), the
        void (index == len(materials)) as air; the simulator's occupancy alpha is 1 but in voids."""
        index = np.asarray(index)
        phi = np.asarray(phi, dtype=np.float64)
        S = len(self.materials)
        tab = {k: np.array([getattr(m, k) for m in self.materials] + [0.0]) for k in ("E", "nu", "rho", "viscosity")}
        scale = self.infill_coefficient * phi**self.infill_exponent
        solid = index < S
        out = dict(E=np.where(solid, tab["E"][index] * scale, VOID_E),
                   nu=np.where(solid, tab["nu"][index], VOID_NU),
                   rho=np.where(solid, tab["rho"][index] * phi, AIR_DENSITY / VOID_ALPHA),
                   viscosity=np.where(solid, tab["viscosity"][index] * scale, 0.0),
                   alpha=np.where(solid, 1.0, VOID_ALPHA))
        return out

    def density(self, index: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """mass per volume [kg/m^3] of each tet as built (air in voids)"""
        e = self.effective(index, phi)
        return e["rho"] * e["alpha"]


def load_palette(name_or_path: str | Path) -> Palette:
    """A palette from a TOML file, or a shipped one by name (palettes/<name>.toml). Errors name the
    file and the key."""
    import tomllib

    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        q = PALETTES_DIR / f"{name_or_path}.toml"
        if not q.exists():
            known = ", ".join(sorted(x.stem for x in PALETTES_DIR.glob("*.toml")))
            raise ValueError(f"palette {name_or_path}: no such file or shipped palette (shipped: {known})")
        p = q
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"{p}: no such palette file") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML: {e}") from None
    known = {"name", "source", "infill_min", "infill_exponent", "infill_coefficient", "void", "material"}
    extra = set(data) - known
    if extra:
        raise ValueError(f"{p}: {sorted(extra)[0]}: unknown key (allowed: {', '.join(sorted(known))})")
    mats = []
    for i, m in enumerate(data.get("material", [])):
        mkeys = {"name", "E", "nu", "rho", "viscosity", "infill", "source"}
        bad = set(m) - mkeys
        if bad:
            raise ValueError(f"{p}: material[{i}].{sorted(bad)[0]}: unknown key (allowed: {', '.join(sorted(mkeys))})")
        for key in ("name", "E", "nu", "rho"):
            if key not in m:
                raise ValueError(f"{p}: material[{i}].{key}: missing")
        for key in ("E", "nu", "rho", "viscosity"):
            if key in m and (isinstance(m[key], bool) or not isinstance(m[key], (int, float))):
                raise ValueError(f"{p}: material[{i}].{key}: expected a number, got {m[key]!r}")
        if "infill" in m and not isinstance(m["infill"], bool):
            raise ValueError(f"{p}: material[{i}].infill: expected true or false, got {m['infill']!r}")
        mats.append(PaletteMaterial(name=str(m["name"]), E=float(m["E"]), nu=float(m["nu"]), rho=float(m["rho"]),
                                    viscosity=float(m.get("viscosity", 0.0)), infill=bool(m.get("infill", False)),
                                    source=str(m.get("source", ""))))
    for key in ("infill_min", "infill_exponent", "infill_coefficient"):
        if key in data and (isinstance(data[key], bool) or not isinstance(data[key], (int, float))):
            raise ValueError(f"{p}: {key}: expected a number, got {data[key]!r}")
    if "void" in data and not isinstance(data["void"], bool):
        raise ValueError(f"{p}: void: expected true or false, got {data['void']!r}")
    try:
        return Palette(name=str(data.get("name", p.stem)), materials=tuple(mats),
                       infill_min=float(data.get("infill_min", 1.0)),
                       infill_exponent=float(data.get("infill_exponent", 2.0)),
                       infill_coefficient=float(data.get("infill_coefficient", 1.0)),
                       void=bool(data.get("void", True)), source=str(data.get("source", "")))
    except ValueError as e:
        raise ValueError(f"{p}: {e}") from None
