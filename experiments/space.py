"""The search space of a sweep, as a small TOML file a user writes, checked before anything runs.

A space file::

    # what the trials are ranked by (the command's --metric and --mode win)
    metric = "e_rms_last_5s"
    mode = "min"

    [fixed]                      # every trial's values
    T = 10.0
    scenario = "probing"

    [space]                      # what varies
    gamma1 = { loguniform = [100.0, 10000.0] }   # log-uniform draws (--num-samples of them)
    gamma2 = { grid = [0.1, 1.0, 10.0] }          # every value, in every combination
    ell = { uniform = [0.5, 2.0] }
    seed = { integer = [0, 9] }                  # both ends included
    critic = { choice = ["law", "improvement"] }  # one drawn per trial
    # values that go together: each table of the grid is one trial's set
    row = { grid = [{ basis = "poly", features = 10 }, { basis = "rbf", features = 25 }] }

The parameters are the experiment's trial parameters
(:mod:`experiments._trial`: its command's flags, by their Python names).
Grids multiply; each of the ``--num-samples`` samples runs every grid point
with fresh draws of the rest. :func:`load` raises :class:`SpaceError`, naming
the field, for an unknown key or parameter, an empty grid or range, a value of
the wrong type, or one the experiment refuses (each grid value and each
range's ends are checked by the experiment's own ``trial_settings``).
"""

from __future__ import annotations

import itertools
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

from . import _trial

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

KINDS = ("grid", "choice", "uniform", "loguniform", "integer")
#: the figure trials are ranked by: the metric, or the worst value where a trial diverged
RANK = "rank"
TOP_LEVEL = ("metric", "mode", "fixed", "space")


class SpaceError(ValueError):
    """A space file that cannot be swept; the message names the file and the field."""


@dataclass(frozen=True)
class Dimension:
    """One entry of ``[space]``: ``kind`` (one of :data:`KINDS`) and its ``values``.

    ``grid`` and ``choice`` hold the values (a table: parameters set together),
    the ranges their two ends.
    """

    name: str
    kind: str
    values: tuple

    @property
    def grouped(self) -> bool:
        return self.kind in ("grid", "choice") and isinstance(self.values[0], dict)

    def candidates(self) -> list:
        """The values the experiment checks: every grid/choice value, or a range's ends."""
        return list(self.values)

    def tune(self):
        """The Ray Tune domain of this dimension (imports Ray)."""
        from ray import tune

        if self.kind == "grid":
            return tune.grid_search(list(self.values))
        if self.kind == "choice":
            return tune.choice(list(self.values))
        if self.kind == "uniform":
            return tune.uniform(*self.values)
        if self.kind == "loguniform":
            return tune.loguniform(*self.values)
        return tune.randint(self.values[0], self.values[1] + 1)  # Tune's upper end is excluded


@dataclass(frozen=True)
class Space:
    """A checked space: ``fixed`` values, ``dimensions``, the file's ``metric``/``mode``."""

    experiment: str
    fixed: dict
    dimensions: dict = field(default_factory=dict)
    metric: str | None = None
    mode: str | None = None
    source: str = ""

    def grid_size(self) -> int:
        return math.prod(len(d.values) for d in self.dimensions.values() if d.kind == "grid")

    def param_space(self) -> dict:
        """The config space Ray Tune takes (the fixed values as they are)."""
        return {**self.fixed, **{name: d.tune() for name, d in self.dimensions.items()}}

    def swept(self) -> list:
        """The names of the parameters that vary (a group's members, not its label)."""
        names = []
        for d in self.dimensions.values():
            names += sorted({k for v in d.values for k in v}) if d.grouped else [d.name]
        return names


def parameters_of(config: dict, space: Space) -> dict:
    """A trial's parameters from its config: groups (tables of a grid or choice) spread out."""
    out = {}
    for name, value in config.items():
        if name in space.dimensions and space.dimensions[name].grouped:
            out.update(value)
        else:
            out[name] = value
    return out


def ranked(figures: dict, metric: str, mode: str) -> dict:
    """``figures`` with :data:`RANK`: the metric, or the worst value (``inf`` for ``'min'``)
    where the trial diverged or the metric is not a finite number (not admissible, never
    settled); absent where the figures do not hold the metric (yet)."""
    if metric not in figures and not figures.get("diverged"):
        return figures
    value = figures.get(metric)
    good = _trial.finite_number(value) and not figures.get("diverged")
    return {**figures, RANK: float(value) if good else (math.inf if mode == "min" else -math.inf)}


def _dimension(name, entry, known, where) -> Dimension:
    if not isinstance(entry, dict) or len(entry) != 1:
        raise SpaceError(f"{where}: must be a table with one of {', '.join(KINDS)} "
                         f"(a value every trial shares goes under [fixed]), got {entry!r}")
    (kind, values), = entry.items()
    if kind not in KINDS:
        raise SpaceError(f"{where}: unknown kind {kind!r}; one of {', '.join(KINDS)}")
    if not isinstance(values, list):
        raise SpaceError(f"{where}.{kind}: must be a list, got {values!r}")
    grouped = kind in ("grid", "choice") and bool(values) and isinstance(values[0], dict)
    if not grouped and name not in known:  # a group's name is a label; its members are checked
        raise _unknown(name, known, where)
    where = f"{where}.{kind}"
    if kind in ("grid", "choice"):
        if not values:
            raise SpaceError(f"{where}: empty: give at least one value")
        if any(isinstance(v, dict) != grouped for v in values):
            raise SpaceError(f"{where}: mixes tables and values: each entry must be a table "
                             f"of parameters, or each a value of {name!r}")
        for i, value in enumerate(values):
            if grouped:
                for key, v in value.items():
                    _check(key, v, known, f"{where}[{i}].{key}")
            else:
                _check(name, value, known, f"{where}[{i}]")
        return Dimension(name, kind, tuple(values))
    if len(values) != 2 or not all(_trial.finite_number(v) for v in values):
        raise SpaceError(f"{where}: must be [low, high], two finite numbers, got {values!r}")
    low, high = values
    action = known[name]
    if kind == "integer":
        if not all(isinstance(v, int) for v in values):
            raise SpaceError(f"{where}: must be two integers, got {values!r}")
        if low > high:
            raise SpaceError(f"{where}: empty range: low {low} is above high {high}")
        _check(name, low, known, where)
    else:
        if action.type is int:
            raise SpaceError(f"{where}: {name} takes integers: use integer = [low, high]")
        if not low < high:
            raise SpaceError(f"{where}: empty range: low {low} must be below high {high}")
        if kind == "loguniform" and low <= 0:
            raise SpaceError(f"{where}: a log-uniform range needs low > 0, got {low}")
        _check(name, float(low), known, where)
    return Dimension(name, kind, (low, high))


def _unknown(name, known, where):
    return SpaceError(f"{where}: {name!r} is not a parameter of this experiment; its "
                      f"parameters: {', '.join(sorted(known))}")


def _check(name, value, known, where):
    if name not in known:
        raise _unknown(name, known, where)
    try:
        _trial.check_value(name, known[name], value)
    except ValueError as err:
        raise SpaceError(f"{where}: {err}") from None


def load(path, experiment: str, module) -> Space:
    """The space of the file ``path`` for ``module`` (an experiment with trial functions)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise SpaceError(f"--space {str(path)!r}: cannot be read: {err.strerror}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SpaceError(f"{path}: not valid TOML: {err}") from None
    for key in raw:
        if key not in TOP_LEVEL:
            raise SpaceError(f"{path}: unknown key {key!r}; a space file has "
                             f"{', '.join(TOP_LEVEL)}")
    known = _trial.parameters(module.trial_parser())
    fixed, entries = raw.get("fixed", {}), raw.get("space", {})
    for section, value in (("fixed", fixed), ("space", entries)):
        if not isinstance(value, dict):
            raise SpaceError(f"{path}: [{section}] must be a table, got {value!r}")
    for name, value in fixed.items():
        _check(name, value, known, f"{path}: fixed.{name}")
    dims = {name: _dimension(name, entry, known, f"{path}: space.{name}")
            for name, entry in entries.items()}
    space = Space(experiment, dict(fixed), dims, raw.get("metric"), raw.get("mode"), str(path))
    seen = {name: "fixed" for name in fixed}
    for name, d in dims.items():
        for member in (sorted({k for v in d.values for k in v}) if d.grouped else [name]):
            if member in seen:
                raise SpaceError(f"{path}: space.{name}: {member!r} is also set in "
                                 f"{seen[member]}")
            seen[member] = f"space.{name}"
    for key, value in (("metric", space.metric), ("mode", space.mode)):
        if value is not None and not isinstance(value, str):
            raise SpaceError(f"{path}: {key} must be a string, got {value!r}")
    if space.mode not in (None, "min", "max"):
        raise SpaceError(f"{path}: mode must be 'min' or 'max', got {space.mode!r}")
    _check_values(space, module, path)
    return space


def _check_values(space: Space, module, path) -> None:
    """Each grid value and range end, with the first of the others, through the experiment."""
    first = {name: d.values[0] for name, d in space.dimensions.items()}
    base = {**space.fixed, **first}
    for name, d in itertools.chain([(None, None)], space.dimensions.items()):
        for value in ([None] if d is None else d.candidates()):
            config = base if d is None else {**base, name: value}
            try:
                module.trial_settings(parameters_of(config, space))
            except ValueError as err:
                field = "fixed" if d is None else f"space.{name} = {value!r}"
                raise SpaceError(f"{path}: {field}: {err}") from None
