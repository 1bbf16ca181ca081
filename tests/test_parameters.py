"""The probe's parameter table (afmsim/csrc/afm_probe_params.h) reaches both checks: the
plugin refuses, in the MJCF itself, each number the table's limits refuse in Python."""

import math

import pytest

from afmsim import Plant, _native
from afmsim.parameters import PROBE_KEYS

ROWS = {row.name.decode(): row for row in _native.probe_param_rows()}
NUMERIC = (_native.PARAM_NUMBER, _native.PARAM_INTEGER, _native.PARAM_LIST)


def _below(row) -> str:
    """A value just under the row's lower limit (at it where that end is open)."""
    v = row.lower if row.lower_open else row.lower - 1.0
    return f"{row.lower + 1.0!r} {v!r}" if row.kind == _native.PARAM_LIST else repr(v)


def test_every_key_the_model_sets_is_in_the_table_with_a_meaning():
    """The built-in MJCF configures only keys of the table (a key it sets that the table
    lacks would be refused by the plugin, or set with no unit, limit or doc), and each row
    says what it is."""
    from afmsim.plant import probe_defaults

    assert set(probe_defaults()) <= set(ROWS), set(probe_defaults()) - set(ROWS)
    for key, row in ROWS.items():
        assert row.doc.decode().strip(), key


@pytest.mark.parametrize("key", [k for k, r in ROWS.items()
                                 if r.kind in NUMERIC and math.isfinite(r.lower)])
def test_plugin_refuses_what_the_table_refuses(key):
    value = _below(ROWS[key])
    assert PROBE_KEYS[key][2](value) is not None  # Python refuses it as an override

    def edit(spec):
        plugin = next(p for p in spec.plugins if p.plugin_name == _native.PLUGIN_NAME)
        plugin.config = {**dict(plugin.config), key: value}

    with pytest.raises(ValueError, match=f"afmsim.probe: {key}=.* must be >"):
        Plant(edit=edit)
