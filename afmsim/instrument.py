"""The instrument's imperfections as one preset: the probe side (detector noise, amplitude
ADC, the sample's and scanner's geometry: afmsim.probe's attributes) and the stage side
(sensor and amplifier noise, converters, hysteresis, creep, the servo: afmsim.stage_servo's,
instance zservo). Every value is SI, 0 is off; "ideal" is today's plant bit for bit.

load(name_or_path) gives a preset ("ideal", "lab") or reads a JSON file of field names and
values (an optional "name" and "sources" beside them); Instrument.apply(spec) sets the
attributes that differ from the ideal instrument's in an MJCF spec, the one place where a
preset reaches the model."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from afmsim.parameters import PROBE_KEYS

PROBE, STAGE = "afmsim.probe", "afmsim.stage_servo"


def _f(attr: str, plugin: str, unit: str, doc: str, default: Any = 0.0) -> Any:
    """A field: the MJCF attribute it sets, on which plugin, its unit and one line of doc."""
    return field(default=default, metadata={"attr": attr, "plugin": plugin, "unit": unit,
                                            "doc": doc})


@dataclass(frozen=True)
class Instrument:
    """An instrument: each field SI (its unit in its name), 0 (or "closed") the ideal's."""

    # the probe side (afmsim.probe)
    detector_noise_density_m_rthz: float = _f(
        "detector_noise_density", PROBE, "m/sqrt(Hz)", "deflection detector's white floor")
    detector_noise_corner_hz: float = _f(
        "detector_noise_corner", PROBE, "Hz", "detector's 1/f corner (1/f part = white there)")
    amplitude_adc_bits: int = _f("amplitude_adc_bits", PROBE, "bit",
                                 "ADC of the lock-in and RMS amplitudes", 0)
    amplitude_adc_range_m: float = _f("amplitude_adc_range", PROBE, "m",
                                      "the amplitude ADC's full scale, from 0")
    sample_tilt_x: float = _f("sample_tilt_x", PROBE, "m/m", "sample plane's slope along x")
    sample_tilt_y: float = _f("sample_tilt_y", PROBE, "m/m", "sample plane's slope along y")
    scanner_bow_per_m: float = _f("scanner_bow", PROBE, "1/m",
                                  "scanner bow: z += bow (x^2 + y^2), x, y the scanner's")
    xz_coupling: float = _f("xz_coupling", PROBE, "m/m", "scanner x-to-z coupling: z += c x")
    drift_x_m_s: float = _f("drift_x", PROBE, "m/s", "sample's thermal drift along x")
    drift_y_m_s: float = _f("drift_y", PROBE, "m/s", "sample's thermal drift along y")
    drift_z_m_s: float = _f("drift_z", PROBE, "m/s", "sample's thermal drift along z")
    floor_vibration_amplitudes_m: tuple[float, ...] = _f(
        "floor_vibration_amplitudes", PROBE, "m", "floor vibration's tones on the gap", ())
    floor_vibration_frequencies_hz: tuple[float, ...] = _f(
        "floor_vibration_frequencies", PROBE, "Hz", "their frequencies", ())
    # the stage side (afmsim.stage_servo, instance zservo)
    sensor_noise_density_m_rthz: float = _f("sensor_noise_density", STAGE, "m/sqrt(Hz)",
                                            "z position sensor's noise")
    sensor_bandwidth_hz: float = _f("sensor_bandwidth", STAGE, "Hz",
                                    "z sensor's bandwidth (its noise's)")
    amplifier_noise_density_m_rthz: float = _f("amplifier_noise_density", STAGE, "m/sqrt(Hz)",
                                               "HV amplifier's noise, as free stroke")
    dac_bits: int = _f("dac_bits", STAGE, "bit", "DAC of the z command over the z travel", 0)
    sensor_adc_bits: int = _f("sensor_adc_bits", STAGE, "bit",
                              "ADC of the z sensor over the z travel", 0)
    hysteresis_ratio: float = _f("hysteresis_ratio", STAGE, "1",
                                 "piezo hysteresis loop's width over the stroke")
    hysteresis_operators: int = _f("hysteresis_operators", STAGE, "1",
                                   "Prandtl-Ishlinskii play operators", 0)
    creep_ratio: float = _f("creep_ratio", STAGE, "1", "piezo creep over the step")
    creep_time_min_s: float = _f("creep_time_min", STAGE, "s", "creep's shortest time")
    creep_time_max_s: float = _f("creep_time_max", STAGE, "s", "creep's longest time")
    servo: str = _f("servo", STAGE, "-", "the stage's internal sensor servo: closed or open",
                    "closed")
    stage_seed: int = _f("seed", STAGE, "-", "seed of the stage's noise", 0)
    # what it is and where each value comes from
    name: str = "custom"
    sources: Mapping[str, str] = field(default_factory=dict, compare=False)
    file: str = field(default="", compare=False)  # the JSON file it was read from

    @property
    def is_ideal(self) -> bool:
        """Whether it sets nothing (every value the ideal's: the model as it is)."""
        return not (self.attributes(PROBE) or self.attributes(STAGE))

    @property
    def label(self) -> str:
        """What summaries and recordings call it: the preset's name, or the file."""
        return self.file or self.name

    def __post_init__(self) -> None:
        for f in value_fields():
            v = getattr(self, f.name)
            if isinstance(f.default, tuple):
                object.__setattr__(self, f.name, tuple(v))
            msg = _check(f, getattr(self, f.name))
            if msg:
                raise ValueError(f"instrument {self.name}: {f.name}={v!r}: {msg}")
        amps, freqs = self.floor_vibration_amplitudes_m, self.floor_vibration_frequencies_hz
        if len(amps) != len(freqs):
            raise ValueError(f"instrument {self.name}: floor_vibration_amplitudes_m has "
                             f"{len(amps)} tones, floor_vibration_frequencies_hz {len(freqs)}")
        if self.amplitude_adc_bits and not self.amplitude_adc_range_m > 0:
            raise ValueError(f"instrument {self.name}: amplitude_adc_bits="
                             f"{self.amplitude_adc_bits} needs amplitude_adc_range_m > 0")

    def attributes(self, plugin: str) -> dict[str, str]:
        """The MJCF attributes of one plugin (PROBE or STAGE) that differ from the ideal
        instrument's, as config strings."""
        out = {}
        for f in value_fields():
            v = getattr(self, f.name)
            if f.metadata["plugin"] == plugin and v != f.default:
                out[f.metadata["attr"]] = _text(v)
        return out

    def apply(self, spec: Any) -> None:
        """Set this instrument's attributes in an MJCF spec (mujoco.MjSpec) before it is
        compiled: the probe's and the zservo stage's, those that differ from the ideal's
        (so that "ideal" leaves the model as it is)."""
        for plugin in (PROBE, STAGE):
            attrs = self.attributes(plugin)
            if not attrs:
                continue
            inst = next((p for p in spec.plugins if p.plugin_name == plugin), None)
            if inst is None:
                raise ValueError(f"instrument {self.name}: the model has no {plugin} instance "
                                 f"to set {', '.join(attrs)} on")
            inst.config = {**dict(inst.config), **attrs}

    def describe(self) -> list[str]:
        """One line a value: field, value, unit, what it is and its source."""
        lines = [f"instrument: {self.name}" + (f" ({self.file})" if self.file else "")]
        for f in value_fields():
            v = getattr(self, f.name)
            shown = " ".join(f"{x:g}" for x in v) if isinstance(v, tuple) else (
                v if isinstance(v, str) else f"{v:g}")
            lines.append(f"  {f.name} = {shown or '-'} {f.metadata['unit']}: "
                         f"{f.metadata['doc']} [{self.sources.get(f.name, 'not given')}]")
        return lines

    def resolutions(self, z_travel_m: float) -> dict[str, float | None]:
        """The converters' resolutions, m per LSB (None: that converter is off): the amplitude
        ADC over its range, the z DAC and the z sensor's ADC over the z travel (m)."""
        def lsb(bits: int, span: float) -> float | None:
            return span / 2**bits if bits else None
        return {"amplitude_adc_m_per_lsb": lsb(self.amplitude_adc_bits,
                                               self.amplitude_adc_range_m),
                "dac_m_per_lsb": lsb(self.dac_bits, z_travel_m),
                "sensor_adc_m_per_lsb": lsb(self.sensor_adc_bits, z_travel_m)}


def value_fields() -> list[dataclasses.Field]:
    """The fields that set an MJCF attribute, in their order."""
    return [f for f in dataclasses.fields(Instrument) if "attr" in f.metadata]


def _text(v: Any) -> str:
    if isinstance(v, tuple):
        return " ".join(repr(float(x)) for x in v)
    return v if isinstance(v, str) else repr(v if isinstance(v, int) else float(v))


def _check(f: dataclasses.Field, v: Any) -> str | None:
    """Why value v of field f is refused, or None."""
    if isinstance(f.default, str):
        return None if v in ("closed", "open") else "must be closed or open"
    items = v if isinstance(f.default, tuple) else (v,)
    for x in items:
        if isinstance(x, bool) or not isinstance(x, numbers.Real) or not math.isfinite(x):
            return "must be a finite number"
        if isinstance(f.default, int) and x != int(x):
            return "must be a whole number"
    if f.metadata["plugin"] == PROBE:
        return PROBE_KEYS[f.metadata["attr"]][2](_text(v) if items else "0")
    if isinstance(f.default, int) and not 0 <= v <= (64 if f.name.endswith("bits") else 10**4):
        return f"must be in [0, {64 if f.name.endswith('bits') else 10**4}]"
    return None if v >= 0 else "must be >= 0"


# ------------------------------------------------------------------ the presets

_P517 = "PI P-517.3CD data sheet class (the reference paper's stage)"
_LAB_VALUES: dict[str, tuple[Any, str]] = {
    "detector_noise_density_m_rthz": (
        100e-15, "assumed: optical-lever detectors of commercial AFMs read 50 to 300 fm/sqrt(Hz) "
        "(low-noise designs 17 fm/sqrt(Hz): Fukuma et al., Rev. Sci. Instrum. 76, 053704 (2005)); "
        "the paper read the lever with a laser Doppler vibrometer"),
    "detector_noise_corner_hz": (
        1e3, "assumed: laser intensity and pointing 1/f noise below about 1 kHz"),
    "amplitude_adc_bits": (16, "assumed: the 16-bit data acquisition of the class"),
    "amplitude_adc_range_m": (100e-9, "assumed: full scale at twice the 52 nm free amplitude"),
    "sample_tilt_x": (1e-3, "assumed: a sample mounted by hand, levelled to 1 mrad"),
    "sample_tilt_y": (-5e-4, "assumed: as sample_tilt_x"),
    "scanner_bow_per_m": (4.0, "assumed: flexure stage flatness of 10 nm at 50 um of travel"),
    "xz_coupling": (1e-4, "assumed: out-of-plane crosstalk of 0.01 %, 10 nm over 100 um"),
    "drift_x_m_s": (3e-11, "assumed: thermal drift of 2 nm/min in a lab without enclosure"),
    "drift_y_m_s": (-2e-11, "assumed: as drift_x_m_s"),
    "drift_z_m_s": (1.7e-11, "assumed: thermal drift of 1 nm/min"),
    "floor_vibration_amplitudes_m": (
        (1e-10, 5e-11), "assumed: residual floor vibration on a passive isolation table"),
    "floor_vibration_frequencies_hz": ((25.0, 100.0), "assumed: building and pump tones"),
    "sensor_noise_density_m_rthz": (
        1.8e-12, f"{_P517}: capacitive sensors of 0.1 nm resolution (the paper), taken as "
                 "0.1 nm RMS over the sensor bandwidth: 0.1 nm / sqrt(3 kHz)"),
    "sensor_bandwidth_hz": (3e3, "assumed: E-509-class sensor electronics (not checked)"),
    "amplifier_noise_density_m_rthz": (
        4e-13, "assumed: an E-505-class amplifier's noise of about 0.8 mV RMS over 100 kHz "
        "(a figure of the class, not checked against its data sheet here) times 20 um / "
        "120 V"),
    "dac_bits": (16, "the issue's 16-bit DAC of the z command"),
    "sensor_adc_bits": (16, "assumed: 16-bit acquisition of the z sensor"),
    "hysteresis_ratio": (0.12, "PI's tutorial Piezoelectrics in Positioning: open-loop "
                               "hysteresis 10 to 15 % of the stroke (as recalled, not checked "
                               "here)"),
    "hysteresis_operators": (10, "assumed: 10 play operators resolve the loop"),
    "creep_ratio": (0.02, "PI's tutorial Piezoelectrics in Positioning: creep of about 1 to "
                      "2 % a time decade (as recalled, not checked here)"),
    "creep_time_min_s": (0.01, "assumed: creep's fastest time"),
    "creep_time_max_s": (100.0, "assumed: creep's slowest time"),
    "servo": ("closed", f"{_P517}: closed loop on its capacitive sensor (the paper)"),
    "stage_seed": (0, "seed 0"),
}
PRESETS = ("ideal", "lab")


@functools.cache
def preset(name: str) -> Instrument:
    """A preset by name (made on first use: its checks read the plugin's table, which
    importing afmsim must not need)."""
    if name == "ideal":
        return Instrument(name="ideal", sources={f.name: "ideal: off" for f in value_fields()})
    if name == "lab":
        return Instrument(name="lab", **{k: v for k, (v, _) in _LAB_VALUES.items()},
                          sources={k: s for k, (_, s) in _LAB_VALUES.items()})
    raise ValueError(f"instrument {name!r} is not one of {', '.join(PRESETS)}")


def __getattr__(name: str) -> Instrument:  # IDEAL and LAB, made on first use
    if name in ("IDEAL", "LAB"):
        return preset(name.lower())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def load(name_or_path: str | Path | Instrument | None) -> Instrument:
    """A preset by name ("ideal", "lab"; None is ideal), an Instrument as it is, or a JSON
    file: an object of field names and values (missing fields off), with an optional
    "name" and "sources" (field -> source); unknown keys are refused by name."""
    if name_or_path is None:
        return preset("ideal")
    if isinstance(name_or_path, Instrument):
        return name_or_path
    key = str(name_or_path)
    if key in PRESETS:
        return preset(key)
    path = Path(key)
    if path.suffix.lower() != ".json" and not path.is_file():
        raise ValueError(f"instrument {key!r} is not one of {', '.join(PRESETS)} nor a .json file")
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise ValueError(f"instrument file {key}: {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"instrument file {key}: not JSON ({e.msg}, line {e.lineno})") from None
    if not isinstance(data, dict):
        raise ValueError(f"instrument file {key}: must hold a JSON object of field: value")
    known = {f.name for f in value_fields()}
    unknown = sorted(set(data) - known - {"name", "sources"})
    if unknown:
        raise ValueError(f"instrument file {key}: unknown key {unknown[0]!r}; known: "
                         f"{', '.join(sorted(known))}, name, sources")
    sources = data.get("sources", {})
    if not isinstance(sources, dict):
        raise ValueError(f"instrument file {key}: sources must be an object of field: source")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
              if k in known}
    return Instrument(name=str(data.get("name", path.stem)), sources=dict(sources), file=key,
                      **values)
