"""The probe plugin's parameter table, as the plugin exports it (afm_probe_params.h): each
key's unit, meaning and limits, and the checks that turn overrides into the plugin's
configuration strings. The values of the default plant live in models/afm.xml; the plugin
checks them again when the model is compiled."""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Mapping
from typing import Any

from afmsim import _native


# check(value) returns an error message or None.
def _num(lo=None, hi=None, lo_open=False, hi_open=False, integer=False):
    def check(v: Any) -> str | None:
        if isinstance(v, bool):  # float(True) is 1: a flag is not a quantity
            return f"{v!r} is not a number"
        try:
            x = float(v)
        except (TypeError, ValueError):
            return f"{v!r} is not a number"
        if not math.isfinite(x):
            return f"{v!r} is not finite"
        if integer and x != int(x):
            return f"{v!r} is not a whole number"
        if lo is not None and (x <= lo if lo_open else x < lo):
            return f"{x!r} must be {'>' if lo_open else '>='} {lo!r}"
        if hi is not None and (x >= hi if hi_open else x > hi):
            return f"{x!r} must be {'<' if hi_open else '<='} {hi!r}"
        return None

    return check


def _choice(*options: str):
    def check(v: Any) -> str | None:
        return None if v in options else f"{v!r} is not one of {', '.join(options)}"

    return check


def _list(check_item):
    def check(v: Any) -> str | None:
        items = str(v).split()
        for it in items:
            msg = check_item(it)
            if msg:
                return msg
        return None

    return check


def _limit(value: float, text: bytes) -> float | int | None:
    """A limit of the C table as it is written there (1 as 1, 1e7 as 10000000.0); None for
    AFM_UNBOUNDED."""
    if math.isinf(value):
        return None
    return int(value) if text.decode().lstrip("-").isdigit() else value


def _row_check(row: _native.ProbeParamRow):
    """The check of one row of the C table, by its kind (afm_probe_params.h)."""
    kind = row.kind
    if kind == _native.PARAM_CHOICE:
        return _choice(*row.choices.decode().split())
    if kind == _native.PARAM_NAME:
        return lambda v: None
    number = _num(_limit(row.lower, row.lower_text), _limit(row.upper, row.upper_text),
                  bool(row.lower_open), bool(row.upper_open),
                  integer=kind == _native.PARAM_INTEGER)
    return _list(number) if kind == _native.PARAM_LIST else number


class _ProbeKeys(Mapping):
    """A plugin's table (rows: its reader in _native), read on first use: importing afmsim
    must not need the library, so that a missing one is reported where the plant is
    made, in one line."""

    def __init__(self, rows=_native.probe_param_rows) -> None:
        self._read = rows

    @functools.cached_property
    def _rows(self) -> dict[str, tuple[str, str, Any]]:
        return {row.name.decode(): (row.unit.decode(), row.doc.decode(), _row_check(row))
                for row in self._read()}

    def __getitem__(self, key: str) -> tuple[str, str, Any]:
        return self._rows[key]

    def __iter__(self):
        return iter(self._rows)

    def __len__(self) -> int:
        return len(self._rows)


#: Probe plugin configuration: key -> (unit, description, check), from the plugin's table
#: (afmsim/csrc/afm_probe_params.h), so that the plugin and Python name the same keys.
PROBE_KEYS: Mapping[str, tuple[str, str, Any]] = _ProbeKeys()
#: The z stage's drive electronics (afmsim.stage_servo), likewise from its table
#: (afmsim/csrc/afm_servo_params.h).
STAGE_KEYS: Mapping[str, tuple[str, str, Any]] = _ProbeKeys(_native.servo_param_rows)


def describe_tip(tip_radius_m: float, cone_half_angle_rad: float | None = None) -> str:
    """One line on a tip: the apex sphere of tip_radius_m, on a cone of that half-angle
    where one is given (Plant.tip_description gives the simulated tip's)."""
    r = tip_radius_m * 1e9
    if cone_half_angle_rad is not None:
        deg = math.degrees(cone_half_angle_rad)
        return f"tip: cone of {deg:.4g} deg half-angle on an apex sphere of R = {r:g} nm"
    return f"tip: sphere of R = {r:g} nm"


def _format(v: Any) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, (list, tuple)):
        return " ".join(_format(x) for x in v)
    return repr(float(v)) if not isinstance(v, bool) else str(int(v))


def validate_probe_config(config: Mapping[str, Any]) -> dict[str, str]:
    """Check probe overrides and return them as plugin config strings.

    Raises ValueError naming the key, the value and the limit.
    """
    return _validate(config, PROBE_KEYS, ProbeParameterError)


def validate_stage_config(config: Mapping[str, Any]) -> dict[str, str]:
    """Check overrides of the z stage's electronics (STAGE_KEYS) and return them as
    plugin config strings; StageParameterError names the key, the value and the limit."""
    return _validate(config, STAGE_KEYS, StageParameterError)


def _validate(config: Mapping[str, Any], keys: Mapping[str, tuple[str, str, Any]],
              error: type) -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in config.items():
        if key not in keys:
            known = ", ".join(sorted(keys))
            raise ValueError(f"unknown {error.what} parameter {key!r}; known: {known}")
        if isinstance(value, (str, numbers.Real)):  # numbers are checked as numbers
            msg = keys[key][2](value)
        elif isinstance(value, (list, tuple)):  # lists as the config string they become
            msg = next((f"{x!r} is not a number" for x in value
                        if isinstance(x, bool) or not isinstance(x, (numbers.Real, str))), None)
            msg = msg or keys[key][2](_format(value))
        else:
            msg = f"{value!r} is not a number, a string or a list"
        if msg:
            raise error(key, value, msg)
        out[key] = _format(value)
    return out


class ProbeParameterError(ValueError):
    """A probe parameter refused: its key, the value given and why (the message names all
    three; the command line names the option the user typed instead)."""

    what = "probe"

    def __init__(self, key: str, value: Any, reason: str) -> None:
        super().__init__(f"{self.what} parameter {key}={value!r}: {reason}")
        self.probe_key, self.value, self.reason = key, value, reason

    def __reduce__(self):  # across processes as it was raised
        return type(self), (self.probe_key, self.value, self.reason)


class StageParameterError(ValueError):
    """A parameter of the z stage's electronics refused (Plant(stage=...)): its key, the
    value given and why."""

    what = "stage"

    def __init__(self, key: str, value: Any, reason: str) -> None:
        super().__init__(f"stage parameter {key}={value!r}: {reason}")
        self.stage_key, self.value, self.reason = key, value, reason

    def __reduce__(self):
        return type(self), (self.stage_key, self.value, self.reason)


def check_tip_fits(tip_radius: Any, half_x_m: float, half_y_m: float) -> None:
    """Refuse an apex sphere (radius, m) wider than half the heightfield's longer side (a
    line's profile may be 2 pixels deep): contact searches would cover all of it."""
    limit = max(half_x_m, half_y_m)
    if float(tip_radius) > limit:
        raise ProbeParameterError(
            "tip_radius", tip_radius,
            f"the apex sphere must fit on the sample: at most {limit:g} m, half the longer "
            f"side of its heightfield ({2 * half_x_m:g} x {2 * half_y_m:g} m)")


def markdown_table(model_values: Mapping[str, str],
                   keys: Mapping[str, tuple[str, str, Any]] = PROBE_KEYS) -> str:
    """A plugin's parameters (keys: PROBE_KEYS or STAGE_KEYS) as docs/parameters.md shows
    them: key, unit, the built-in model's value (model_values: its MJCF's config;
    "(plugin)" where it leaves one out), meaning."""
    rows = ["| key | unit | built-in model | meaning |", "|---|---|---|---|"]
    for key, (unit, text, _) in keys.items():
        value = model_values.get(key)
        rows.append(f"| `{key}` | {unit or '-'} | {f'`{value}`' if value else '(plugin)'} "
                    f"| {text} |")
    return "\n".join(rows) + "\n"

