"""COLOSSEUM's robustness table for a checkpoint: success under each perturbation factor alone,
under all of them at once and under none, per task, in one compiled sweep a task.

    python -m cpjax.train.robustness --ckpt RUN [--tasks T1,T2] [--episodes 25] [--seeds 3]
                                     [--factors F1,F2] [--out RUN/robustness]

For every task the settings are: none, each factor of cpjax.sim.perturb that applies to the
task, and "all" (every one that applies). Every setting plays the same episodes (keys and
variations of the evaluation's seeds, as `python -m cpjax.train.evaluate`), so a setting's
drop against none is a paired difference; a factor's strengths are a per-episode input, so
the settings x seeds x episodes of a task are one batch of one program. A factor that does not
apply to a task is reported "n/a" with the reason: none is silently left out.

Writes (atomically) OUT/robustness.json: per task and setting the success per seed, mean,
population std and the drop (none's mean minus the setting's), and the reasons of the n/a
cells; OUT/robustness.md: the table in percent, "mean +- std (drop)"; OUT/robustness.png: a
heatmap of the means. stdout: the Markdown table, then one line of JSON (timings).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from cpjax import cli, io
from cpjax import config as cfgmod
from cpjax.errors import BadInput
from cpjax.nets import policy, text
from cpjax.sim import perturb
from cpjax.sim.generate import episode_keys
from cpjax.sim.tasks import get_task, get_tasks, vocabulary
from cpjax.train import checkpoint
from cpjax.train import evaluate as ev
from cpjax.train.distributed import global_array, make_mesh
from cpjax.train.loop import CKPT_NAME
from cpjax.train.state import init_state

NONE = "none"  # perturb.table_settings' first setting
NAME = "robustness"  # OUT/robustness.json, .md, .png
# The four tasks of the Cortical Policy paper's COLOSSEUM table (appendix, "Detailed Results on
# COLOSSEUM"): drag stick (reach_and_drag), place wine, stack cups, insert peg.
PAPER_TASKS = ("reach_and_drag", "place_wine_at_rack_location", "stack_cups", "insert_onto_square_peg")


def summarise(success: np.ndarray, names: list[str]) -> dict:
    """success bool [settings, seeds, episodes] -> {setting: per_seed, mean, std, drop}."""
    per_seed = success.mean(axis=2)  # [settings, seeds]
    out = {}
    for i, n in enumerate(names):
        out[n] = {"per_seed": [float(x) for x in per_seed[i]], "mean": float(per_seed[i].mean()),
                  "std": float(per_seed[i].std()), "drop": float(per_seed[0].mean() - per_seed[i].mean())}
    return out


def robustness(params, cfg, tasks, episodes: int, seeds: int, factors=perturb.FACTOR_NAMES, vocab=(), glc_params=None,
               progress=None) -> dict:
    """{task: {"settings": {setting: summary}, "not_applied": {factor: why}, "seconds": s}}.
    One program a task over settings x seeds x episodes environments."""
    mesh = make_mesh()
    rep, env = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    params = jax.tree.map(lambda x: ev._place(x, rep), policy.for_inference(params))
    glc_params = None if glc_params is None else jax.tree.map(lambda x: ev._place(x, rep), glc_params)
    out = {}
    for ti, name in enumerate(tasks):
        task = get_task(name)
        rows, skipped = perturb.table_settings(task, tuple(factors))
        world = perturb.world(task, cfg.sim.scene)  # with the distractor slots
        ks, vs = zip(*[episode_keys(cfg.eval.seed + 1000 * s + ti, task, 0, episodes) for s in range(seeds)])
        keys, variations = np.concatenate(ks), np.concatenate(vs)  # the evaluation's episodes, seed by seed
        tok, mask = text.tokenize([task.instruction(int(v)) for v in variations], cfg.net.text_len, cfg.net.text_vocab,
                                  vocab or vocabulary())
        n = len(rows)
        e = n * keys.shape[0]
        e_pad = -(-e // mesh.size) * mesh.size
        tile = lambda a: np.concatenate([a] * n)  # noqa: E731  (every setting plays the same episodes)
        strengths = np.repeat(np.stack([s for _, s in rows]), keys.shape[0], axis=0)
        pad = lambda a: np.concatenate([a, np.repeat(a[:1], e_pad - e, axis=0)])  # noqa: E731
        args = [global_array(pad(a), env) for a in (tile(np.asarray(keys)), tile(np.asarray(variations)), tile(tok), tile(mask),
                                                    strengths)]
        fn = ev.eval_fn(world, task, cfg, False, False, mesh)
        t0 = time.time()
        res = fn(params, glc_params, args[0], args[1], args[2], args[3], args[4])
        success = np.asarray(res.success)[:e].reshape(n, seeds, episodes)
        dt = time.time() - t0
        out[name] = {"settings": summarise(success, [r for r, _ in rows]), "not_applied": skipped,
                     "episodes": episodes, "seeds": seeds, "seconds": round(dt, 1)}
        if progress is not None:
            progress(name, dt)
    return out


def columns(results: dict, factors=perturb.FACTOR_NAMES) -> list[str]:
    """none, the factors, all."""
    return [NONE, *factors, perturb.ALL]


def markdown(results: dict, factors=perturb.FACTOR_NAMES) -> str:
    """Tasks as rows, settings as columns: success "mean +- std (drop)" in percent, n/a where
    a factor does not apply (the reasons under the table)."""
    cols = columns(results, factors)
    lines = ["| task | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    notes = []
    for name, r in results.items():
        cells = []
        for c in cols:
            s = r["settings"].get(c)
            if s is None:
                cells.append("n/a")
            elif c == NONE:
                cells.append(f"{100 * s['mean']:.1f} +- {100 * s['std']:.1f}")
            else:
                cells.append(f"{100 * s['mean']:.1f} +- {100 * s['std']:.1f} ({0.0 - 100 * s['drop'] + 0.0:+.1f})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        notes += [f"- {name}, {f}: n/a, {why}" for f, why in r["not_applied"].items()]
    n = next(iter(results.values())) if results else None
    head = (f"Success (%) under each setting, mean +- std over {n['seeds']} seed{'s' * (n['seeds'] > 1)} of "
            f"{n['episodes']} episodes (the change against none, on the same episodes)." if n else "")
    return "\n".join([head, "", *lines, "", *notes]).strip()


def heatmap(results: dict, factors=perturb.FACTOR_NAMES, cell: int = 64) -> np.ndarray:
    """An RGB image of the mean success, tasks down, settings across (grey: n/a)."""
    cols = columns(results, factors)
    names = list(results)
    left, top = 230, 150
    img = np.full((top + cell * len(names) + 10, left + cell * len(cols) + 10, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for j, c in enumerate(cols):
        x = left + j * cell + cell // 2
        label = np.full((16, top - 10, 3), 255, np.uint8)
        cv2.putText(label, c, (2, 12), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        rot = np.rot90(label)  # the column names read upwards
        img[top - 10 - rot.shape[0]:top - 10, x - 8:x + 8] = rot[:, :16]
    for i, name in enumerate(names):
        y = top + i * cell
        cv2.putText(img, name[:28], (4, y + cell // 2 + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for j, c in enumerate(cols):
            x = left + j * cell
            s = results[name]["settings"].get(c)
            if s is None:
                colour, text_ = (200, 200, 200), "n/a"
            else:
                v = s["mean"]
                colour = tuple(int(a) for a in (255 * (1 - v), 255 * v, 60))  # red (0%) to green (100%)
                text_ = f"{100 * v:.0f}"
            cv2.rectangle(img, (x, y), (x + cell - 2, y + cell - 2), colour, -1)
            cv2.putText(img, text_, (x + 12, y + cell // 2 + 4), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cpjax.train.robustness", description="COLOSSEUM's robustness table")
    p.add_argument("--ckpt", required=True, help="a checkpoint directory (RUN/checkpoint) or a run directory")
    p.add_argument("--tasks", default=",".join(PAPER_TASKS), help="comma-separated (default: the paper's four COLOSSEUM tasks)")
    p.add_argument("--episodes", type=cfgmod.integer, default=25, help="a task, setting and seed")
    p.add_argument("--seeds", type=cfgmod.integer, default=3)
    p.add_argument("--factors", default=",".join(perturb.FACTOR_NAMES), help="the factors, each alone (and all of them)")
    p.add_argument("--out", default=None, help="default: RUN/robustness")
    return p


def check_args(args):
    """(tasks, factors), or BadInput: before the checkpoint is read."""
    cfgmod.check_flag("--episodes", args.episodes, cfgmod.EPISODES)
    cfgmod.check_flag("--seeds", args.seeds, cfgmod.SEEDS)
    factors = perturb.parse(args.factors).factors
    if perturb.ALL in factors:
        raise BadInput("--factors: name factors (every table has an 'all' column of those that apply)")
    return tuple(t.name for t in get_tasks(args.tasks)), factors


def _main(args) -> int:
    tasks, factors = check_args(args)
    ckpt = Path(args.ckpt)
    if (ckpt / CKPT_NAME / "meta.json").exists():
        ckpt = ckpt / CKPT_NAME
    cfg = checkpoint.config_of(ckpt)
    cfgmod.check_instructions(cfg, [get_task(t) for t in tasks])
    out = cli.check_dir(Path(args.out) if args.out else ckpt.parent / NAME, "--out")
    state = checkpoint.restore(ckpt, init_state(cfg), cfg, only="net.")
    t0 = time.time()
    results = robustness(state.params, cfg, tasks, args.episodes, args.seeds, factors, checkpoint.read_vocab(ckpt),
                         state.frozen, progress=lambda t, s: sys.stderr.write(f"robustness {t}: {s:.1f}s\n"))
    table = markdown(results, factors)
    io.write_text(out / f"{NAME}.json", io.dumps({"ckpt": str(ckpt), "tasks": results}, indent=1, sort_keys=True))
    io.write_text(out / f"{NAME}.md", table + "\n")
    ok, png = cv2.imencode(".png", np.ascontiguousarray(heatmap(results, factors)[..., ::-1]))
    if not ok:
        raise OSError(f"cv2 could not encode {out / NAME}.png")
    with io.atomic_file(out / f"{NAME}.png") as tmp:
        tmp.write_bytes(png.tobytes())
    print(table)
    n = sum(len(r["settings"]) * r["episodes"] * r["seeds"] for r in results.values())
    print(json.dumps({"out": str(out), "episodes": n, "seconds": round(time.time() - t0, 1),
                      "sweep_seconds": {t: r["seconds"] for t, r in results.items()}, "device": jax.devices()[0].device_kind}))
    return 0


def main(argv=None) -> int:
    return cli.run(_main, _parser().parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
