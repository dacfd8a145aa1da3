"""A sweep's spec: ``[base]``, ``[axes]``, ``[random]`` and ``[sweep]`` of a TOML file, every
point validated by ``rbadv attack``'s own parser and ``rbadv.attack.config.AttackConfig`` before
anything runs (:func:`load_spec` -> :class:`Spec`), and the names of what a sweep folder holds."""
from __future__ import annotations

import argparse
import itertools
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path


STATE = "sweep-state.json"
SPEC_COPY = "spec.toml"
TRIAL_INFO = "trial.json"
TUNE_NAME = "tune"
TABLES = ("base", "axes", "random", "sweep")
SWEEP_SETTINGS = {"name": "a string", "cpus_per_trial": "an integer >= 1", "max_concurrent": "an integer >= 1"}
MANAGED = ("resume", "out", "json", "force", "allow_changed_scene", "debug")
"""``rbadv attack`` options the sweep sets itself (per trial), or that make no sense in a trial
(listed before some exist: main's attack has gained ``--force``/``--allow-changed-scene``)"""
DISTRIBUTIONS = {"uniform": "[low, high]", "loguniform": "[low, high], 0 < low", "randint": "[low, high] inclusive",
                 "choice": "[value, ...]"}
FINISHED, FAILED, PENDING = "finished", "failed", "pending"


# ----------------------------------------------------------------------------------------- spec
class SpecError(ValueError):
    """A bad spec: one line, ``rbadv: <file>: <key>: <what is wrong> (allowed: ...)``."""

    def __init__(self, file, key: str, what: str, allowed: str):
        self.file, self.key, self.what, self.allowed = str(file), key, what, allowed
        super().__init__(f"rbadv: {file}: {key}: {what} (allowed: {allowed})")


@dataclass
class Option:
    """One ``rbadv attack`` option as a spec key."""

    name: str
    kind: str
    """"bool", "int", "float" or "str\""""
    choices: tuple | None = None

    def describe(self) -> str:
        if self.choices:
            return ", ".join(map(str, self.choices))
        return {"bool": "true or false", "int": "an integer", "float": "a number", "str": "a string"}[self.kind]


def _attack_parser() -> argparse.ArgumentParser:
    from rbadv.attack import options as attack

    p = argparse.ArgumentParser(prog="rbadv attack", add_help=False)
    attack.add_arguments(p)
    return p


def attack_options() -> dict[str, Option]:
    """``rbadv attack``'s options (read from its parser, so an option added there is a spec key)."""
    out = {}
    for a in _attack_parser()._actions:
        if a.dest in MANAGED or a.dest == "help":
            continue
        if isinstance(a, argparse._StoreTrueAction):
            kind = "bool"
        elif a.type is int:
            kind = "int"
        elif a.type is float:
            kind = "float"
        else:
            kind = "str"
        out[a.dest] = Option(a.dest, kind, tuple(a.choices) if a.choices else None)
    return out


def _check_value(file, key: str, opt: Option, v) -> None:
    ok = {"bool": lambda x: isinstance(x, bool),
          "int": lambda x: isinstance(x, int) and not isinstance(x, bool),
          "float": lambda x: isinstance(x, (int, float)) and not isinstance(x, bool),
          "str": lambda x: isinstance(x, str)}[opt.kind]
    if not ok(v):
        raise SpecError(file, key, f"got {v!r} ({type(v).__name__})", opt.describe())
    if opt.choices and v not in opt.choices:
        raise SpecError(file, key, f"got {v!r}", opt.describe())


def _label(v) -> str:
    s = f"{v:g}" if isinstance(v, float) else str(v)
    return re.sub(r"[^A-Za-z0-9._+-]", "-", Path(s).name if ("/" in s) else s)[:40]


@dataclass
class Spec:
    """A parsed, validated spec and its expanded points."""

    path: Path
    text: str
    base: dict
    axes: dict
    random: dict
    settings: dict
    points: list = field(default_factory=list)
    """[{index, name, params (every attack option given), varying ({key: value} of axes/random)}]"""

    @property
    def varying(self) -> list[str]:
        return list(self.axes) + [k for k in self.random if k not in ("samples", "rng_seed")]


def _resolve_path(value: str, spec_dir: Path) -> Path | None:
    for base in (spec_dir, Path.cwd()):
        p = Path(value) if Path(value).is_absolute() else base / value
        if p.exists():
            return p.resolve()
    return None


def _normalise_paths(file, key: str, params: dict, spec_dir: Path) -> None:
    """Scene and init_field paths made absolute (a trial runs in its own working directory):
    relative to the spec's folder, else to the current one."""
    from rbadv.scene import SCENES_DIR

    sc = params.get("scene")
    if isinstance(sc, str) and not (SCENES_DIR / f"{sc}.toml").is_file():
        p = _resolve_path(sc, spec_dir)
        if p is None:
            known = ", ".join(sorted(x.stem for x in SCENES_DIR.glob("*.toml")))
            raise SpecError(file, f"{key}.scene", f"{sc!r} is neither a scene name nor an existing file",
                            f"{known} or a .toml path (relative to the spec's folder or the current one)")
        params["scene"] = str(p)
    fld = params.get("init_field")
    if isinstance(fld, str):
        from rbadv.field.structured import is_spec

        if not is_spec(fld):
            p = _resolve_path(fld, spec_dir)
            if p is not None:
                params["init_field"] = str(p)


def _sample(file, key: str, opt: Option, dist, rng):
    where = f"random.{key}"
    if isinstance(dist, list):
        dist = {"choice": dist}
    if not (isinstance(dist, dict) and len(dist) == 1 and next(iter(dist)) in DISTRIBUTIONS):
        raise SpecError(file, where, f"got {dist!r}",
                        "a table with one of " + "; ".join(f"{k} = {v}" for k, v in DISTRIBUTIONS.items())
                        + " (or a plain list: a choice)")
    kind, arg = next(iter(dist.items()))
    if kind == "choice":
        if not (isinstance(arg, list) and arg):
            raise SpecError(file, where, f"choice: got {arg!r}", "a non-empty list of values")
        for v in arg:
            _check_value(file, where, opt, v)
        return arg[int(rng.integers(len(arg)))]
    if not (isinstance(arg, list) and len(arg) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                            for x in arg) and arg[0] <= arg[1]):
        raise SpecError(file, where, f"{kind}: got {arg!r}", DISTRIBUTIONS[kind] + ", low <= high")
    lo, hi = arg
    if kind == "randint":
        if opt.kind not in ("int", "float") or not all(isinstance(x, int) for x in arg):
            raise SpecError(file, where, f"randint for a {opt.kind} option", "randint for integer options")
        v = int(rng.integers(lo, hi + 1))
    elif kind == "loguniform":
        if lo <= 0:
            raise SpecError(file, where, f"loguniform: got low {lo!r}", DISTRIBUTIONS[kind])
        v = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    else:
        v = float(rng.uniform(lo, hi))
    if opt.kind == "int" and kind != "randint":
        raise SpecError(file, where, f"{kind} for the integer option {key}", "randint or choice")
    _check_value(file, where, opt, v)
    return v


def _config_error(file, msg: str, where: dict) -> SpecError:
    """AttackConfig/config_from_args's ``name: got X, allowed: Y`` as a SpecError."""
    name, _, rest = msg.partition(": ")
    what, _, allowed = rest.partition(", allowed: ")
    if not allowed and "(allowed: " in rest:
        what, _, allowed = rest.partition(" (allowed: ")
        allowed = allowed.rstrip(")")
    return SpecError(file, where.get(name, name), what or msg, allowed or "see rbadv attack --help")


def attack_namespace(params: dict, *, out=None, resume=None) -> argparse.Namespace:
    """The ``argparse.Namespace`` ``rbadv attack`` would have for these options."""
    ns = _attack_parser().parse_args([])
    if resume is not None:
        ns.resume = Path(resume)
        return ns
    for k, v in params.items():
        setattr(ns, k, v)
    ns.out = None if out is None else Path(out)
    return ns


def load_spec(path: str | os.PathLike) -> Spec:
    """Read, validate and expand a spec; raises :class:`SpecError`."""
    import tomllib

    import numpy as np

    path = Path(path)
    file = str(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SpecError(file, "-", f"cannot read ({e.strerror})", "a readable TOML file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(file, "-", f"not valid TOML ({e})", "TOML") from None
    for k, v in data.items():
        if k not in TABLES:
            raise SpecError(file, k, "unknown table", ", ".join(f"[{t}]" for t in TABLES))
        if not isinstance(v, dict):
            raise SpecError(file, k, f"expected a table, got {type(v).__name__}", f"[{k}]")
    opts = attack_options()
    allowed = ", ".join(opts)
    base, axes, rnd = data.get("base", {}), data.get("axes", {}), dict(data.get("random", {}))
    settings = dict(data.get("sweep", {}))
    for k, v in settings.items():
        if k not in SWEEP_SETTINGS:
            raise SpecError(file, f"sweep.{k}", "unknown key", ", ".join(SWEEP_SETTINGS))
        good = isinstance(v, str) if k == "name" else (isinstance(v, int) and not isinstance(v, bool) and v >= 1)
        if not good:
            raise SpecError(file, f"sweep.{k}", f"got {v!r}", SWEEP_SETTINGS[k])
    seen = {}
    for table, keys in (("base", base), ("axes", axes), ("random", rnd)):
        for k in keys:
            if table == "random" and k in ("samples", "rng_seed"):
                continue
            if k in MANAGED:
                raise SpecError(file, f"{table}.{k}", "set by rbadv sweep itself (per trial)", allowed)
            if k not in opts:
                raise SpecError(file, f"{table}.{k}", "not an option of rbadv attack", allowed)
            if k in seen:
                raise SpecError(file, f"{table}.{k}", f"also given in [{seen[k]}]", "each key in one table")
            seen[k] = table
    for k, v in base.items():
        _check_value(file, f"base.{k}", opts[k], v)
    for k, vs in axes.items():
        if not (isinstance(vs, list) and vs):
            raise SpecError(file, f"axes.{k}", f"got {vs!r}", "a non-empty list of values")
        for v in vs:
            _check_value(file, f"axes.{k}", opts[k], v)
    samples = rnd.pop("samples", 1 if not rnd else None)
    rng_seed = rnd.pop("rng_seed", 0)
    if rnd and not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= 1):
        raise SpecError(file, "random.samples", f"got {samples!r}", "an integer >= 1 (required with [random])")
    if not (isinstance(rng_seed, int) and not isinstance(rng_seed, bool)):
        raise SpecError(file, "random.rng_seed", f"got {rng_seed!r}", "an integer")
    if "scene" not in seen:
        raise SpecError(file, "scene", "missing", "a scene name (scenes/NAME.toml) or a .toml path, in [base] or [axes]")
    rng = np.random.default_rng(rng_seed)
    draws = [{k: _sample(file, k, opts[k], d, rng) for k, d in rnd.items()} for _ in range(samples or 1)]
    spec = Spec(path=path, text=text, base=dict(base), axes=dict(axes), random=dict(data.get("random", {})),
                settings=settings)
    names = set()
    combos = list(itertools.product(*axes.values())) if axes else [()]
    for combo in combos:
        for draw in draws:
            varying = dict(zip(axes, combo), **draw)
            params = dict(base, **varying)
            where = {k: f"{seen[k]}.{k}" for k in params}
            _normalise_paths(file, seen["scene"], params, path.parent)
            _validate_point(file, params, where)
            i = len(spec.points)
            name = f"{i:03d}" + "".join(f"_{k}={_label(v)}" for k, v in varying.items())[:80]
            assert name not in names
            names.add(name)
            spec.points.append(dict(index=i, name=name, params=params, varying=varying))
    return spec


_SCENES_OK: set = set()


def _validate_point(file, params: dict, where: dict) -> None:
    from rbadv.attack.options import config_from_args
    from rbadv.scene import SceneError, load_scene

    try:
        cfg, _ = config_from_args(attack_namespace(params, out="unused"))
        cfg.validate()
    except ValueError as e:
        raise _config_error(file, str(e), where) from None
    if params["scene"] in _SCENES_OK:
        return
    try:
        load_scene(params["scene"])
        _SCENES_OK.add(params["scene"])
    except (SceneError, ValueError, OSError) as e:
        raise SpecError(file, where["scene"], f"{params['scene']!r}: {str(e).splitlines()[0]}",
                        "a valid scene (see scenes/*.toml)") from None
