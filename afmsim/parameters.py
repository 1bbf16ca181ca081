"""The probe plugin's parameter table: each key's unit, meaning and limits, and the checks
that turn overrides into the plugin's configuration strings. The values of the default
plant live in models/afm.xml; the plugin checks them again when the model is compiled."""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from typing import Any


# Probe plugin configuration: key -> (unit, description, check). check(value) returns
# an error message or None. The defaults live in models/afm.xml.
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


PROBE_KEYS: dict[str, tuple[str, str, Any]] = {
    "mode": ("", "fast (plugin-integrated cantilever) or reference (MuJoCo joint)",
             _choice("fast", "reference")),
    "force_model": ("", "tip-sample force model", _choice("dmt", "hertz", "lj", "jkr")),
    "tip_radius": ("m", "tip radius R (the apex sphere; at most half the sample "
                   "heightfield's longer side)", _num(0, lo_open=True)),
    "tip_shape": ("", "sphere, or cone (capped by the apex sphere, tangent to it)",
                  _choice("sphere", "cone")),
    "cone_half_angle": ("rad", "the cone's half-angle from its axis (tip_shape cone)",
                        _num(0, math.pi / 2, True, True)),
    "tip_youngs_modulus": ("Pa", "tip Young's modulus", _num(0, lo_open=True)),
    "tip_poisson_ratio": ("", "tip Poisson ratio", _num(-1, 0.5, True, True)),
    "sample_youngs_modulus": ("Pa", "sample Young's modulus", _num(0, lo_open=True)),
    "sample_poisson_ratio": ("", "sample Poisson ratio", _num(-1, 0.5, True, True)),
    "hamaker": ("J", "Hamaker constant H", _num(0)),
    "a0": ("m", "intermolecular distance a0", _num(0, lo_open=True)),
    "viscosity": ("Pa s", "Kelvin-Voigt viscosity (dmt, hertz)", _num(0)),
    "work_of_adhesion": ("J/m^2", "JKR work of adhesion (default H / (12 pi a0^2))",
                         _num(0, lo_open=True)),
    "f0": ("Hz", "first resonance frequency", _num(0, lo_open=True)),
    "k": ("N/m", "first-mode stiffness", _num(0, lo_open=True)),
    "q": ("", "first-mode quality factor", _num(0.5, lo_open=True)),
    "nmodes": ("", "number of eigenmodes", _num(1, 4, integer=True)),
    "mode_frequency_ratios": ("", "f_n / f_1 for modes 2.. (Euler-Bernoulli default)",
                              _list(_num(0, lo_open=True))),
    "mode_stiffness_ratios": ("", "k_n / k_1 for modes 2.. (default (f_n/f_1)^2)",
                              _list(_num(0, lo_open=True))),
    "mode_q": ("", "Q of modes 2.. (default Q_1 f_n / f_1)", _list(_num(0.5, lo_open=True))),
    "mode_drive_ratios": ("", "drive force on modes 2.. relative to mode 1 (default 0)",
                          _list(_num())),
    "free_amplitude": ("m", "free amplitude the drive gives at resonance", _num(0)),
    "drive_frequency": ("Hz", "drive frequency (default f0)", _num(0, lo_open=True)),
    "burst_samples": ("", "raw deflection samples kept (at the demodulator rate)",
                      _num(0, 1e7, integer=True)),
    "lockin_order": ("", "lock-in low-pass order", _num(1, 8, integer=True)),
    "lockin_bandwidth": ("Hz", "lock-in low-pass -3 dB bandwidth", _num(0, lo_open=True)),
    "rms_order": ("", "RMS-to-DC converter low-pass order", _num(1, 8, integer=True)),
    "rms_bandwidth": ("Hz", "RMS-to-DC converter -3 dB bandwidth", _num(0, lo_open=True)),
    "temperature": ("K", "thermal noise temperature (0: off)", _num(0)),
    "seed": ("", "thermal noise seed", _num(0, 2**53, integer=True)),
    "servo_period": ("s", "servo period T (at most 0.1 s: one step of the plant)",
                     _num(0, 0.1, lo_open=True)),
    "substeps_per_cycle": ("", "fine sub-steps per cycle of the drive or the fastest driven "
                           "mode (integrator contact), of the highest mode (rk4-fixed)",
                           _num(8)),
    "coarse_ratio": ("", "fine sub-steps per coarse (free-flight) sub-step, at most (the "
                     "contact integrator lowers it to sample the highest mode 2.5 times per "
                     "cycle)",
                     _num(1, integer=True)),
    "fine_gap": ("m", "gap below which fine sub-steps are used", _num(0)),
    "far_gap": ("m", "gap beyond which coarse sub-steps use the two-stage scheme", _num(0)),
    "integrator": ("", "fast mode's sub-step rule: contact (per cycle of the tip's motion, "
                   "undriven modes carried exactly) or rk4-fixed (per cycle of the highest "
                   "mode)", _choice("contact", "rk4-fixed")),
    "sample_geom": ("", "heightfield geom of the sample", lambda v: None),
    "tip_site": ("", "site at the tip apex", lambda v: None),
    "cantilever_joint": ("", "reference mode: the cantilever's slide joint", lambda v: None),
}


def describe_tip(config: Mapping[str, str]) -> str:
    """One line on the tip of a probe configuration (Plant.config)."""
    r = float(config.get("tip_radius", "7e-9")) * 1e9
    if config.get("tip_shape", "sphere") == "cone":
        deg = math.degrees(float(config.get("cone_half_angle", "0.3490658503988659")))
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
    out: dict[str, str] = {}
    for key, value in config.items():
        if key not in PROBE_KEYS:
            known = ", ".join(sorted(PROBE_KEYS))
            raise ValueError(f"unknown probe parameter {key!r}; known: {known}")
        if isinstance(value, (str, numbers.Real)):  # numbers are checked as numbers
            msg = PROBE_KEYS[key][2](value)
        elif isinstance(value, (list, tuple)):  # lists as the config string they become
            msg = next((f"{x!r} is not a number" for x in value
                        if isinstance(x, bool) or not isinstance(x, (numbers.Real, str))), None)
            msg = msg or PROBE_KEYS[key][2](_format(value))
        else:
            msg = f"{value!r} is not a number, a string or a list"
        if msg:
            raise ProbeParameterError(key, value, msg)
        out[key] = _format(value)
    return out


class ProbeParameterError(ValueError):
    """A probe parameter refused: its key, the value given and why (the message names all
    three; the command line names the option the user typed instead)."""

    def __init__(self, key: str, value: Any, reason: str) -> None:
        super().__init__(f"probe parameter {key}={value!r}: {reason}")
        self.probe_key, self.value, self.reason = key, value, reason

    def __reduce__(self):  # across processes as it was raised
        return type(self), (self.probe_key, self.value, self.reason)


def check_tip_fits(tip_radius: Any, half_x_m: float, half_y_m: float) -> None:
    """Refuse an apex sphere (radius, m) wider than half the heightfield's longer side (a
    line's profile may be 2 pixels deep): contact searches would cover all of it."""
    limit = max(half_x_m, half_y_m)
    if float(tip_radius) > limit:
        raise ProbeParameterError(
            "tip_radius", tip_radius,
            f"the apex sphere must fit on the sample: at most {limit:g} m, half the longer "
            f"side of its heightfield ({2 * half_x_m:g} x {2 * half_y_m:g} m)")


def markdown_table(model_values: Mapping[str, str]) -> str:
    """The probe's parameters as docs/parameters.md shows them: key, unit, the built-in
    model's value (model_values: its MJCF's config; "(plugin)" where it leaves one out),
    meaning."""
    rows = ["| key | unit | built-in model | meaning |", "|---|---|---|---|"]
    for key, (unit, text, _) in PROBE_KEYS.items():
        value = model_values.get(key)
        rows.append(f"| `{key}` | {unit or '-'} | {f'`{value}`' if value else '(plugin)'} "
                    f"| {text} |")
    return "\n".join(rows) + "\n"

