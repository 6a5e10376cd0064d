"""`make demo`: train the pixel ECL agent (ECL on IFactor's latents) on cartpole-distractor with
the `tiny` preset on the CPU, evaluate it (returns, block identifiability, the learned latent mask
grouped to blocks) and export trajectory videos and the mask heatmap, all into one run dir; then
render a short random-action episode of every pixel env into RUN/videos/envs/.

    latent-ecl demo --out runs/demo

Rerunning resumes the training where it stopped (a finished run only re-evaluates and re-exports).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import envs
from latent_ecl import api
from latent_ecl_cli import gallery
from latent_ecl_cli.common import announce_rendering, cli, parser

AGENT = "ecl"


@cli
def main(argv=None, prog=None) -> dict:
    p = parser(prog or "latent-ecl demo", __doc__)
    p.add_argument("--out", default="runs/demo", help="run dir")
    p.add_argument("--steps", type=int, default=None, help="env steps (default: the tiny preset's, 20,000)")
    p.add_argument("--episodes", type=int, default=2, help="evaluation episodes")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="extra config overrides")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    start = time.time()
    out = Path(args.out)
    make_env = envs.factory("cartpole-distractor")
    announce_rendering(make_env, args.quiet)
    print(f"[demo] 1/3 training {AGENT} on cartpole-distractor (preset tiny, CPU) -> {out}", flush=True)
    api.train(make_env, AGENT, out, "tiny", 0, args.steps, ["device=cpu", *args.overrides], quiet=args.quiet)
    t_train = time.time() - start
    print(f"[demo] 2/3 evaluating ({args.episodes} episodes, identifiability, the block graph)", flush=True)
    result = api.evaluate(out, make_env, args.episodes, quiet=args.quiet)
    print("[demo] 3/3 exporting trajectories", flush=True)
    written = api.export_trajectories(out, make_env, episodes=1)
    print("[demo] + random-action videos of every pixel env", flush=True)
    gallery.main(["--out", str(out / "videos" / "envs"), "--steps", "60"])
    wall = time.time() - start
    summary = {"wall_s": round(wall, 1), "train_s": round(t_train, 1), "return_mean": result["return_mean"],
               "env_steps": result["env_steps"]}
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    print(f"\n[demo] done in {wall / 60:.1f} min (training {t_train / 60:.1f} min)")
    print(f"[demo] run dir        {out}/  (config.yaml, metrics.jsonl, TensorBoard events, ckpt/, replay/)")
    print(f"[demo] evaluation     {out / 'eval.json'}  (return {result['return_mean']:.1f}, random actions "
          f"{result['random_return_mean']:.1f})")
    print(f"[demo] causal mask    {out / 'causal_mask.npz'}  (latent variables x (variables + action))")
    for path in written:
        print(f"[demo] video          {path}")
    print(f"[demo] env videos     {out / 'videos' / 'envs'}/  (random actions, every pixel env)")
    print(f"[demo] TensorBoard:   tensorboard --logdir {out}")
    return summary
