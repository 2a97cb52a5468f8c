"""Prints every scalar of a TensorBoard log directory as JSON, read with TensorBoard's own
reader (not skysep's): {run: {tag: [[step, value], ...]}}. Used by tests/observability.rs.

usage: tb_scalars.py LOGDIR
"""
import json
import sys

from tensorboard.backend.event_processing import event_multiplexer

mux = event_multiplexer.EventMultiplexer()
mux.AddRunsFromDirectory(sys.argv[1])
mux.Reload()
out = {}
for run, tags in mux.Runs().items():
    out[run] = {
        tag: [[e.step, e.value] for e in mux.Scalars(run, tag)] for tag in tags.get("scalars", [])
    }
json.dump(out, sys.stdout)
