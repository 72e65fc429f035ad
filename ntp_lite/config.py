"""Presets, the one tiny switch, and config hashing.

Every stage owns a frozen dataclass config with three presets: ``tiny()`` (tests and notebooks under
``pytest --nbmake``), ``default()`` (the README's main job) and ``paper()`` (the paper's studies at the largest
scale the machine allows). :func:`for_preset` picks one by name; :func:`preset_name` resolves the name a run
should use, reading ``NTP_LITE_TINY`` in exactly one place.

One override dialect (:func:`override`: field names or dotted paths, nested dicts, JSON lists as tuples) serves a
recipe in every form: ``--set PATH=VALUE`` on every stage's command line, the JSON specs of the lever rows and the
Python dicts of the studies, so a recipe is data that hashes the same whichever form wrote it. The command line is
argparse with this dialect rather than a dataclass-to-CLI library (tyro, draccus, simple-parsing were weighed):
those derive one flag per nested field (``--teacher.hurry-after-steps``), a second spelling of every path beside
the JSON specs', and they would parse what :class:`Validated` already checks (each field's bound and unit live in
:func:`param`, once).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

PRESETS = ("tiny", "default", "paper")
TINY_ENV = "NTP_LITE_TINY"

C = TypeVar("C")


class NtpLiteError(Exception):
    """Base of every error the kit raises on purpose. Its message names the file, field or flag at fault, so the
    CLI prints it as one line (``ntp_lite.cli.console``) instead of a traceback."""


class ConfigError(NtpLiteError, ValueError):
    """A configuration value is invalid; the message names the field, what came and what was expected."""


@dataclasses.dataclass(frozen=True)
class Check:
    """A field's declared constraint (see :func:`param`): bounds, an int, a choice, or a sequence of ``length``
    values each within the bounds. Every config reports a violation with one template naming the field."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    integer: bool = False
    choices: tuple | None = None
    length: int | None = None  # a sequence of exactly this many values (-1: one or more); bounds apply to each
    optional: bool = False  # None is allowed
    unit: str = ""

    def ok(self, v: Any) -> bool:
        if v is None:
            return self.optional
        if self.length is not None:
            try:
                items = list(v)
            except TypeError:
                return False
            n_ok = len(items) >= 1 if self.length == -1 else len(items) == self.length
            return n_ok and all(self._scalar_ok(x) for x in items)
        return self._scalar_ok(v)

    def _scalar_ok(self, v: Any) -> bool:
        if self.choices is not None:
            return v in self.choices
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            return False
        if self.integer and not isinstance(v, (int, np.integer)):
            return False
        if not np.isfinite(v):
            return False
        return ((self.ge is None or v >= self.ge) and (self.gt is None or v > self.gt)
                and (self.le is None or v <= self.le) and (self.lt is None or v < self.lt))

    def describe(self) -> str:
        if self.choices is not None:
            what = f"one of {self.choices}"
        else:
            lo = f"[{self.ge:g}" if self.ge is not None else f"({self.gt:g}" if self.gt is not None else None
            hi = f"{self.le:g}]" if self.le is not None else f"{self.lt:g})" if self.lt is not None else None
            bounds = (f"in {lo}, {hi}" if lo and hi else f">= {self.ge:g}" if self.ge is not None
                      else f"> {self.gt:g}" if self.gt is not None else f"<= {self.le:g}" if self.le is not None
                      else f"< {self.lt:g}" if self.lt is not None else "")
            what = " ".join(x for x in ("an int" if self.integer else "a finite number", bounds, self.unit) if x)
        if self.length is not None:
            what = ("one or more values, each " if self.length == -1 else f"{self.length} values, each ") + what
        return what + (" (or None)" if self.optional else "")


def param(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING, added: bool = False,
          **check: Any):
    """A config field with a declared :class:`Check`, e.g. ``step_period: float = param(0.36, gt=0, unit="s")``.

    ``added=True`` marks a field added after artifacts were made: :func:`to_dict` (and so :func:`config_hash` and every
    config JSON an artifact carries) leaves it out while it holds its default, so adding an opt-in field changes no
    existing config hash (no cached dataset, run or row goes stale); set to anything else, it counts like every
    field."""
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata={"check": Check(**check), "added": added})


def check_of(field: dataclasses.Field) -> Check | None:
    """The :class:`Check` a config field was declared with (:func:`param`), or None."""
    return field.metadata.get("check")


class Validated:
    """Mixin for config dataclasses: ``__post_init__`` checks every field declared with :func:`param` (one message
    template: ``Class.field: expected …, got …``), then the class's ``_cross_checks()`` for constraints between
    fields."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        for f in dataclasses.fields(self):
            check = check_of(f)
            if check is not None and not check.ok(v := getattr(self, f.name)):
                raise ConfigError(f"{name}.{f.name}: expected {check.describe()}, got {v!r}")
        self._cross_checks()

    def _cross_checks(self) -> None:
        pass


class Presets(Validated):
    """Mixin for config dataclasses: each of ``tiny()``, ``default()`` and ``paper()`` is the class's field defaults
    unless the class overrides it (``for_preset`` picks one by name); fields are checked as :class:`Validated`."""

    @classmethod
    def default(cls):
        return cls()

    @classmethod
    def tiny(cls):
        return cls()

    @classmethod
    def paper(cls):
        return cls()


def tiny_mode() -> bool:
    """True when ``NTP_LITE_TINY`` is set to a true value. The only reader of that variable."""
    return os.environ.get(TINY_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def preset_name(requested: str | None = None) -> str:
    """The preset a run uses: ``requested`` if given, else ``tiny`` in tiny mode, else ``default``."""
    name = requested if requested is not None else ("tiny" if tiny_mode() else "default")
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown preset {name!r}; expected one of {PRESETS}")
    return name


def for_preset(cls: type[C], name: str | None = None) -> C:
    """``cls.tiny()``, ``cls.default()`` or ``cls.paper()`` for the resolved preset ``name``."""
    return getattr(cls, preset_name(name))()


def to_dict(cfg: Any) -> Any:
    """A JSON-ready view of a (nested) config dataclass. A field declared ``added`` (:func:`param`) is left out while
    it holds its default, so the configs, hashes and artifacts made before it was added stay what they were."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)
                if not (f.metadata.get("added") and getattr(cfg, f.name) == _default(f))}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {str(k): to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, Path):
        return str(cfg)
    if hasattr(cfg, "item") and callable(cfg.item):  # numpy scalars
        return cfg.item()
    return cfg


def _default(f: dataclasses.Field) -> Any:
    """A field's default value (its factory's product for a nested config)."""
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def _jsonish(v: Any) -> Any:
    """JSON lists as the tuples frozen configs hold (nested lists too)."""
    return tuple(_jsonish(x) for x in v) if isinstance(v, list) else v


def _as_floats_like(current: Any, value: Any) -> Any:
    """``value`` with an int made a float where ``current`` holds a float (in a tuple: element by element; every
    element when ``current`` holds only floats; each like the first when it holds tuples): 0 and 0.0 are one config,
    and must be one config hash."""
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, tuple) and isinstance(value, tuple):
        if current and all(isinstance(c, float) for c in current):
            return tuple(_as_floats_like(0.0, v) for v in value)
        if current and all(isinstance(c, tuple) for c in current):  # e.g. a list of commands: each like the first
            return tuple(_as_floats_like(current[0], v) for v in value)
        if len(current) == len(value):
            return tuple(_as_floats_like(c, v) for c, v in zip(current, value, strict=True))
    return value


def override(cfg: C, changes: dict[str, Any] | None, *, where: str = "", _path: str = "") -> C:
    """``cfg`` with ``changes``: the kit's one way to say how a config differs from a preset.

    Keys are field names or dotted paths into nested configs (``"teacher.hurry_after_steps"``, ``"model.context"``);
    a nested config's value may also be a dict of its own changes (``{"envelope": {"hi": [0.7, 0.15, 0.5]}}``). JSON
    lists become tuples, and an int given for a float (or a tuple of floats) becomes a float, so a recipe written as
    JSON, or with 0 for 0.0, makes the same config (and config hash) as one written in Python. An unknown field is a
    :class:`ConfigError` naming its path (after ``where``, e.g. the flag it came from); values are checked by the
    config itself."""
    if not changes:
        return cfg
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in changes.items():
        head, _, rest = str(key).partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        elif isinstance(value, dict):
            nested.setdefault(head, {}).update(value)
        else:
            flat[head] = value
    names = {f.name for f in dataclasses.fields(cfg)}
    path = _path or f"{type(cfg).__name__}."
    for name in (*flat, *nested):
        if name not in names:
            raise ConfigError(f"{where}{path}{name}: no such field; expected one of {sorted(names)}")
    out = {}
    for name, value in flat.items():
        out[name] = _as_floats_like(getattr(cfg, name), _jsonish(value))
    for name, sub in nested.items():
        current = getattr(cfg, name)
        if not (dataclasses.is_dataclass(current) and not isinstance(current, type)):
            raise ConfigError(f"{where}{path}{name}: not a nested config; give its value, not {sorted(sub)}")
        out[name] = override(current, sub, where=where, _path=f"{path}{name}.")
    try:
        return dataclasses.replace(cfg, **out)
    except ConfigError as e:
        raise ConfigError(f"{where}{e}") from None


def _at_least_one(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return n


def add_common_flags(parser, *, preset: bool = False, seed: int | None = None, seed_help: str | None = None,
                     out: str | None = None, out_help: str | None = None, jobs: int | None = None) -> None:
    """The flags every command of the kit spells alike (each only when asked for; the value is its default):
    ``--preset``, ``--seed``, ``--out`` and ``--jobs`` (worker processes, at least 1)."""
    if preset:
        parser.add_argument("--preset", choices=PRESETS, default=None,
                            help="config preset (default: tiny when NTP_LITE_TINY=1, else default)")
    if seed is not None:
        parser.add_argument("--seed", type=int, default=seed, help=seed_help or f"random seed (default {seed})")
    if out is not None:
        parser.add_argument("--out", default=out, help=out_help or f"output folder (default {out}/)")
    if jobs is not None:
        parser.add_argument("--jobs", type=_at_least_one, default=jobs,
                            help=f"parallel worker processes (default {jobs})")


def add_set_flag(parser) -> None:
    """``--set PATH=VALUE`` (repeatable): any field of the stage's config, in the dialect of :func:`override`."""
    parser.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                        help="set any field of the stage's config, e.g. --set teacher.hurry_after_steps=0 (VALUE is "
                             "JSON; repeatable; applied after the preset and the named flags)")


def cli_config(cfg: C, args, flags: dict[str, str]) -> C:
    """A stage's config from its command line: ``cfg`` (the preset's) with the named flags that were given
    (``flags``: each flag's argparse dest -> the field path it sets), then every ``--set``."""
    for dest, path in flags.items():  # a flag left out is None (a switch: False), never 0
        if (v := getattr(args, dest)) is not None and v is not False:  # one at a time, so an error names its flag
            cfg = override(cfg, {path: v}, where=f"--{dest.replace('_', '-')} ")
    return override(cfg, parse_set(getattr(args, "set", None)), where="--set ")


def parse_floats(flag: str, text: str, n: int, sep: str = ",") -> tuple[float, ...]:
    """``n`` finite numbers from a flag's text (``"0.5,0,0.2"``), or a ConfigError naming the flag."""
    try:
        vals = tuple(float(v) for v in text.split(sep))
    except ValueError:
        vals = ()
    if len(vals) != n or not np.all(np.isfinite(vals)):
        raise ConfigError(f"{flag}: expected {n} finite numbers separated by {sep!r}, got {text!r}")
    return vals


def parse_set(items: list[str] | None, flag: str = "--set") -> dict[str, Any]:
    """``PATH=VALUE`` items (the ``--set`` flag of every stage) as :func:`override` changes; VALUE is JSON
    (``0.3``, ``[0, 0.01]``, ``true``, ``"concat"``) or else a plain string."""
    changes: dict[str, Any] = {}
    for item in items or ():
        path, sep, text = item.partition("=")
        if not sep or not path.strip():
            raise ConfigError(f"{flag}: {item!r}; expected PATH=VALUE, e.g. {flag} teacher.hurry_after_steps=0")
        try:
            changes[path.strip()] = json.loads(text)
        except json.JSONDecodeError:
            changes[path.strip()] = text
    return changes


def config_hash(*cfgs: Any, length: int = 12) -> str:
    """Stable short hash of one or more configs (sorted-key JSON of :func:`to_dict`, SHA-256)."""
    blob = json.dumps([to_dict(c) for c in cfgs], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:length]


@dataclasses.dataclass(frozen=True)
class Stage:
    """A pipeline stage: the function that runs it, ``module.function(cfg, out, *, seed, jobs, **inputs)`` (what its
    command line, ``python -m ntp_lite STAGE``, calls too), and the folder under a run's ``out`` its artifacts go
    in (:func:`stage_dir`)."""

    module: str
    function: str
    folder: str


#: The pipeline's stages, in pipeline order: the one table :mod:`ntp_lite.pipeline` runs and :func:`stage_dir` names
#: folders by. ``dagger`` is ``train --dagger-rounds N``, its runs in the training folder.
STAGES = {"robot": Stage("ntp_lite.robot", "run", "robot"), "rollout": Stage("ntp_lite.rollouts", "run", "datasets"),
          "retarget": Stage("ntp_lite.retarget.stage", "run", "retarget"),
          "train": Stage("ntp_lite.train", "run", "train"), "dagger": Stage("ntp_lite.dagger", "run_stage", "train"),
          "select": Stage("ntp_lite.selection", "run", "select"), "evaluate": Stage("ntp_lite.evaluate", "run", "eval")}


def stage_dir(out: str | Path, stage: str, name: str, *key: Any) -> Path:
    """Where ``stage`` writes its artifact ``name`` under the run folder ``out``: ``out/<stage folder>/<name>-<hash>``,
    the hash over ``key`` — everything that determines the artifact's bytes (configs, seed, inputs), never the
    number of worker processes, so a run with other ``jobs`` resumes the same folder. The one place folders are
    named; every stage's ``run(cfg, out, *, seed, jobs)`` calls it."""
    if stage not in STAGES:
        raise ConfigError(f"stage: unknown stage {stage!r}; expected one of {tuple(STAGES)}")
    return Path(out) / STAGES[stage].folder / f"{name}-{config_hash(*key)}"


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename, so readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def write_config_json(path: str | Path, **cfgs: Any) -> Path:
    """Dump configs (by name) beside an artifact, with their hash."""
    body = {name: to_dict(c) for name, c in cfgs.items()}
    body["config_hash"] = config_hash(*cfgs.values())
    return atomic_write_text(path, json.dumps(body, indent=2, sort_keys=True) + "\n")
