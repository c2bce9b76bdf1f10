"""``s2r-sysid render (LOG.mcap [--episode K] | --policy DIR/policy.zip --rig PRESET)
[--params identified.json] [--overlay] [--anchor S] [--fps 50] [--size 640x480] [--start S]
[--duration S] [--antialias] [--seed N] --out video.mp4|.gif``"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="a video of a log, a model against it, or a policy (offscreen)",
                       description="Replay a log's measured states through the MJCF (the shipped model, or the "
                       "identified one with --params), optionally with the model's open-loop prediction as a "
                       "translucent second cart and pole (--overlay), or render a policy's episode on a virtual "
                       "rig. Renders without a display: MUJOCO_GL=osmesa or egl, chosen automatically unless "
                       "MUJOCO_GL is set.")
    p.add_argument("log", nargs="?", default=None, metavar="LOG.mcap", help="an s2r-log/1 file to replay")
    p.add_argument("--episode", type=int, default=0, metavar="K",
                   help="which episode of the log, or of the policy's run on --rig (the episodes of evaluate "
                        "with the same --seed), 0, 1, ... (default 0)")
    p.add_argument("--policy", default=None, metavar="FILE",
                   help="policy.zip, or lqr:identified.json (an LQR + Kalman filter of that fit at the rig's "
                        "frame period): render it on --rig instead")
    p.add_argument("--rig", default=None, metavar="PRESET", help="the virtual rig for --policy")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="identified.json: draw that model, and overlay its prediction with --overlay")
    p.add_argument("--overlay", action="store_true",
                   help="add the model's open-loop prediction under the same commands (translucent); a log "
                        "without commands is refused")
    p.add_argument("--anchor", type=float, default=2.0, metavar="S",
                   help="put the overlay back on the measurement every S seconds")
    p.add_argument("--fps", type=float, default=50.0)
    p.add_argument("--size", default="640x480", metavar="WxH", help="picture size, px")
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="seconds into the episode")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds of video (default: to the episode's end; a policy: 10 s)")
    p.add_argument("--antialias", action="store_true",
                   help="4x multisampling: smoother edges, about 2x slower without a GPU")
    p.add_argument("--seed", type=int, default=0, help="the virtual rig's seed (--policy)")
    p.add_argument("--out", required=True, metavar="FILE", help="video.mp4 or video.gif")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.render.replay import RenderConfig, run_render
    from s2r_sysid.sim.view import parse_size

    config = RenderConfig(out=args.out, log=args.log, episode=args.episode, policy=args.policy, rig=args.rig,
                          params=args.params, overlay=args.overlay, fps=args.fps, size=parse_size(args.size),
                          start=args.start, duration=args.duration, anchor=args.anchor, seed=args.seed,
                          antialias=args.antialias)
    run_render(config)
    return 0
