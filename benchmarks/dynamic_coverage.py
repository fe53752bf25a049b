"""How much of each policy stage's dynamic view is drawn: the fraction of the last clip frame's
pixels that hit a point (depth >= 0), stage 1 (the whole cube) against stage 2 (the zoomed
cube about the keyframe's target), over the training samples of a record_all demo dataset.
Stage 2 draws only what lies in the zoom box, from stage 1's pose magnified about the box's
centre (render.egocentric.digital_zoom): this says how much of its view that fills.

    python benchmarks/dynamic_coverage.py --data DEMOS [--config cpu_tiny] [--task push_buttons]
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import config as cfgmod
from cpjax.render import cloud as cl
from cpjax.render import egocentric as eg
from cpjax.sim.tasks import vocabulary
from cpjax.train import data, gaze_presets


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, help="a demo dataset recorded with sim.record_all")
    ap.add_argument("--config", default="cpu_tiny", choices=tuple(cfgmod.PRESETS))
    ap.add_argument("--task", default="push_buttons")
    a = ap.parse_args(argv)
    cfg = cfgmod.apply_overrides(cfgmod.preset(a.config), ["variant=E", f"train.tasks={a.task}"])
    spec = gaze_presets.dynamic_spec(cfg)
    samples, _, frames = data.load_training(a.data, cfg, vocabulary())
    draw = jax.jit(lambda f, c: [x.frames[-1, ..., 3] >= 0 for x in eg.policy_clips(
        f.rgb, f.depth, f.intrinsics, f.cam2world, f.virtual, jnp.eye(4), (None, c), spec.ego, spec.glc.image_size)])
    cov = []
    for i in range(len(samples.action)):
        f = jax.tree.map(lambda x, i=i: jnp.asarray(x[samples.clip[i]]), frames)
        hit1, hit2 = draw(f, cl.normalise(jnp.asarray(samples.action[i, :3])))
        cov.append((float(jnp.mean(hit1)), float(jnp.mean(hit2))))
    cov = np.asarray(cov)
    print(json.dumps({"task": a.task, "samples": len(cov), "stage1_median": round(float(np.median(cov[:, 0])), 3),
                      "stage2_median": round(float(np.median(cov[:, 1])), 3),
                      "stage2_p90": round(float(np.percentile(cov[:, 1], 90)), 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
