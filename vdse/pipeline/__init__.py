"""The distributed pipeline: process supervision, the recorder, `vdse run` and `vdse status`."""
