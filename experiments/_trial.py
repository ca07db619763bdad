"""An experiment as a trial of a sweep: a config dict in, progress reports and figures out.

Each experiment that runs as a trial (``experiments.sweep``) has

* ``trial_parser()``: an :class:`argparse.ArgumentParser` whose options are
  the trial's parameters (their ``dest`` names: ``gamma1``, ``probe_until``);
* ``trial_settings(config)``: the config checked, without running anything
  (``ValueError`` naming a bad parameter or value; a sweep checks its space
  with it before it starts);
* ``trial(config, report, log_dir=None) -> dict``: one run of the config,
  calling ``report(metrics)`` about once a simulated second with the figures
  it has so far (``time_s``, the simulated time, among them) and returning
  its figures (plain numbers, strings, ``None``; ``diverged`` and
  ``diverged_at_s`` always). A run that diverges is a result, not an error.
  With ``log_dir``, the run's TensorBoard events go there.

This module holds what they share: the config checked against the parser
(:func:`parse`), and per-run figures made scalars (:func:`scalars`). Nothing
here imports Ray: an experiment is a trial of any scheduler, or of none.
"""

from __future__ import annotations

import argparse
import math

#: options of a command that are about its outputs, not its run: never a trial's parameter
OUTPUT_OPTIONS = frozenset({"help", "out", "no_figures", "quiet", "resume"})


def parameters(parser: argparse.ArgumentParser) -> dict:
    """``{name: action}`` of the trial's parameters (a parser's options, outputs left out)."""
    return {a.dest: a for a in parser._actions
            if a.option_strings and a.dest not in OUTPUT_OPTIONS}


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def finite_number(value) -> bool:
    """A figure that ranks: an int or float (not a bool) that is finite."""
    return _is_number(value) and math.isfinite(value)


def expects(action) -> str:
    """What a parameter takes, in words (for error messages)."""
    if isinstance(action, argparse._StoreTrueAction):
        return "true or false"
    if action.choices is not None:
        one = "one of " + ", ".join(repr(c) for c in action.choices)
    elif action.type is int:
        one = "an integer"
    elif action.type is float:
        one = "a number"
    elif action.type is None:
        one = "a string"
    else:  # a converter of the command line (number or 'none', 'auto' or an integer, ...)
        one = f"a value its flag takes ({action.metavar or action.dest})"
    if isinstance(action.nargs, int):
        return f"a list of {action.nargs} values, each {one}"
    if action.nargs in ("+", "*"):
        return f"a list of values, each {one}"
    return one


def _check_one(action, value) -> bool:
    if action.choices is not None:
        return value in action.choices
    if action.type is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if action.type is float:
        return _is_number(value)
    if action.type is None:
        return isinstance(value, str)
    # a converter: it takes the text; None stands for 'none'
    try:
        action.type("none" if value is None else str(value))
    except (ValueError, TypeError, argparse.ArgumentTypeError):
        return False
    return value is None or isinstance(value, (int, float, str)) and not isinstance(value, bool)


def check_value(name: str, action, value) -> None:
    """Raise ``ValueError`` naming ``name`` where ``value`` is not of the parameter's type."""
    if isinstance(action, argparse._StoreTrueAction):
        ok = isinstance(value, bool)
    elif action.nargs is None or action.nargs == "?":
        ok = _check_one(action, value)
    else:
        ok = (isinstance(value, (list, tuple))
              and (len(value) == action.nargs if isinstance(action.nargs, int)
                   else action.nargs == "*" or len(value) > 0)
              and all(_check_one(action, v) for v in value))
    if not ok:
        raise ValueError(f"{name} must be {expects(action)}, got {value!r}")


def _text(value) -> str:
    return "none" if value is None else repr(value) if isinstance(value, float) else str(value)


def parse(parser: argparse.ArgumentParser, config: dict) -> argparse.Namespace:
    """The parser's namespace for ``config``: its defaults, with the config's values.

    Raises ``ValueError`` for a name that is no parameter (listing them) and
    for a value of the wrong type, naming the parameter.
    """
    known = parameters(parser)
    argv = []
    for name, value in config.items():
        if name not in known:
            raise ValueError(f"{name!r} is not a parameter of this experiment; its parameters: "
                             f"{', '.join(sorted(known))}")
        action = known[name]
        check_value(name, action, value)
        flag = action.option_strings[-1]
        if isinstance(action, argparse._StoreTrueAction):
            argv += [flag] if value else []
        elif isinstance(value, (list, tuple)):
            argv += [flag, *map(_text, value)] if value else []
        else:
            argv += [f"{flag}={_text(value)}"]  # '=': a negative number is no flag
    return parser.parse_args(argv)


def scalars(figures: dict, keys) -> dict:
    """Scalar figures of ``keys``: a per-run list becomes its mean and ``<key>_worst`` (max).

    A list of one run is its value. A non-finite number or ``None`` (never,
    not admissible) is ``None``; a list with one makes the mean and the worst
    ``None``.
    """
    out = {}
    for key in keys:
        value = figures.get(key)
        if isinstance(value, list) and len(value) == 1:
            value = value[0]
        if isinstance(value, list):
            ok = all(finite_number(v) for v in value) and value
            out[key] = sum(value) / len(value) if ok else None
            out[f"{key}_worst"] = max(value) if ok else None
        else:
            out[key] = value if not _is_number(value) or finite_number(value) else None
    return out
