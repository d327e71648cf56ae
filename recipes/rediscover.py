"""Which discovery settings find which graph on a run's own data: re-run its discovery hook on a checkpoint.

    python recipes/rediscover.py RUN_DIR                                   # the run's own settings
    python recipes/rediscover.py RUN_DIR --variant min_effect=5e-5 --variant min_effect=1e-4
    python recipes/rediscover.py RUN_DIR --variant window=4000,min_effect=5e-5 --nodes ego_vel crash0

A learning run's graph comes from data that its own planner collected, which benchmark data sets
(``benchmarks/discovery_continuous.py``) do not reproduce. This tool loads the replay buffer of a
checkpoint of a ``recipes/grader.py`` run (``RUN_DIR/checkpoint.pt``, kept with
``checkpoint.keep=true``, or ``--checkpoint PATH``), builds the run's
:class:`~torchrl_grader.CausalDiscoveryHook` from its ``config.yaml`` (the ``discovery`` keys) and
runs one discovery on the buffer as the hook would at that point (its ``window`` most recent
transitions, the older ones as the rare-event pool), once with the run's settings and once per
``--variant`` (comma-separated ``KEY=VALUE`` of ``discovery`` keys; a value is an int, a float or
YAML: ``true``, ``null``, ``[ego_vel]``). Prints
per setting the SHD, precision and recall against the env's true graph and, for each of
``--nodes`` (default: every state node), the true parents it misses and the parents it adds.
``--json PATH`` writes the same as a list of dicts. Needs a run with an env that has a true graph.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import yaml
from omegaconf import OmegaConf

from torchrl_grader import CausalGraph
from torchrl_grader.trainers import CausalDiscoveryHook

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from model_errors import _recipe  # noqa: E402
from refit import load_buffer, run_files  # noqa: E402

# ``discovery`` config keys -> CausalDiscoveryHook arguments (``every_episodes`` does not matter here)
HOOK_KEYS = ("window", "eta", "test", "min_samples", "screening", "min_informative", "conditioning",
             "interactions", "refine", "rare_events", "rare_pool", "rare_slack", "rare_test", "min_effect",
             "tied_sources", "oracle_columns")


def _value(text: str):
    """A variant's value: an int, a float (``5e-5`` too, which YAML 1.1 reads as a string), or YAML."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return yaml.safe_load(text)


def parse_variant(text: str) -> dict:
    """``"a=1,b=x"`` -> ``{"a": 1, "b": "x"}``; every key must be one of :data:`HOOK_KEYS`."""
    out = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        if "=" not in item:
            raise ValueError(f"variant item {item!r} is not KEY=VALUE.")
        key, value = (x.strip() for x in item.split("=", 1))
        if key not in HOOK_KEYS:
            raise ValueError(f"unknown discovery key {key!r} in variant {text!r}; keys: {list(HOOK_KEYS)}.")
        out[key] = _value(value)
    if not out:
        raise ValueError(f"empty variant {text!r}.")
    return out


def rediscover(run_dir, variants=(), *, checkpoint=None, nodes=None) -> list[dict]:
    """One discovery per setting (the run's, then each of ``variants``, dicts of discovery keys) on
    the checkpoint's buffer; returns one dict per setting (see the module docstring)."""
    cfg_path, ckpt = run_files(run_dir, checkpoint, "rediscover")
    cfg = OmegaConf.load(cfg_path)
    rec = _recipe()
    buffer, _ = load_buffer(ckpt, cfg)
    probe = rec.make_env(cfg, "train", None, cfg.seed)
    base = probe.unwrapped if hasattr(probe, "unwrapped") else probe._env.unwrapped
    layout, true_graph = base.node_layout, getattr(base, "true_graph", None)
    probe.close()
    if true_graph is None:
        raise ValueError("rediscover compares with the env's true graph; this env has none.")
    names = layout.state_names if not nodes else list(nodes)
    unknown = [n for n in names if n not in layout.state_names]
    if unknown:
        raise ValueError(f"--nodes {unknown} are not state nodes; state nodes: {layout.state_names}.")
    run_settings = {k: v for k, v in OmegaConf.to_container(cfg.discovery, resolve=True).items() if k in HOOK_KEYS}
    rows = []
    for variant in [{}] + [dict(v) for v in variants]:
        settings = {**run_settings, **variant}
        graph = CausalGraph.empty(layout)
        kwargs = dict(settings)
        kwargs["oracle_columns"] = list(kwargs.get("oracle_columns") or ())
        hook = CausalDiscoveryHook(buffer, graph, every_episodes=1, true_graph=true_graph, **kwargs)
        start = time.perf_counter()
        metrics = hook.run_discovery()
        adj, true = graph.adjacency.bool(), true_graph.adjacency.bool()
        sources = layout.source_names
        per_node = {}
        for name in names:
            j = layout.state_names.index(name)
            per_node[name] = {"missing": [sources[i] for i in range(len(sources)) if true[i, j] and not adj[i, j]],
                              "extra": [sources[i] for i in range(len(sources)) if adj[i, j] and not true[i, j]]}
        rows.append({"variant": variant, "transitions": int(metrics["discovery_samples"]), "shd": metrics["shd"],
                     "precision": metrics["precision"], "recall": metrics["recall"], "edges": metrics["graph_edges"],
                     "seconds": round(time.perf_counter() - start, 2), "nodes": per_node})
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--variant", action="append", default=[], type=parse_variant,
                   help="comma-separated KEY=VALUE discovery settings (repeatable)")
    p.add_argument("--checkpoint", default=None, help="a checkpoint file instead of RUN_DIR/checkpoint.pt")
    p.add_argument("--nodes", nargs="+", default=None, help="state nodes whose parent errors are printed")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    rows = rediscover(args.run_dir, args.variant, checkpoint=args.checkpoint, nodes=args.nodes)
    print(f"{args.run_dir}: {rows[0]['transitions']} transitions in the discovery window")
    for row in rows:
        label = ",".join(f"{k}={v}" for k, v in row["variant"].items()) or "the run's settings"
        print(f"  {label}: SHD {row['shd']:g}, precision {row['precision']:.2f}, recall {row['recall']:.2f}, "
              f"{row['edges']:g} edges ({row['seconds']:.1f} s)")
        for name, errs in row["nodes"].items():
            if errs["missing"] or errs["extra"]:
                print(f"      {name}: missing {errs['missing']}, extra {errs['extra']}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
