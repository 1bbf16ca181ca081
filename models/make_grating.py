"""Regenerate models/grating_3um.bin, the default sample of models/afm.xml.

Run from the repository root: python models/make_grating.py
"""

from pathlib import Path

from afmsim.samples import grating, write_mujoco_bin

if __name__ == "__main__":
    out = Path(__file__).with_name("grating_3um.bin")
    write_mujoco_bin(grating(), out)
    print(f"wrote {out}")
