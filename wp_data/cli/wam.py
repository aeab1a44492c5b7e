"""CLI for the WAM stages: `wam train`, `serve wam`, `precompute`."""
from __future__ import annotations

from wp_data.cli import output_path
from wp_data.cli import engine, ranges


def register(cli) -> None:
    p = cli.add("train", _train, "train the embedded tiny WAM on LeRobot datasets", group="wam")
    p.add_argument("datasets", nargs="+", metavar="DATASET")
    p.add_argument("--out", required=True, metavar="WAM_DIR", type=output_path)
    p.add_argument("--overwrite", action="store_true", help="replace an --out that is not an earlier `wam train`'s")
    p.add_argument("--steps", type=ranges.positive_int, default=1500)
    p.add_argument("--batch-size", type=ranges.batch_size, default=64)
    p.add_argument("--lr", type=ranges.learning_rate, default=2e-3)
    p.add_argument("--image-size", type=ranges.wam_image_size, default=32, help="side the WAM sees (px, multiple of 8)")
    p.add_argument("--horizon", type=ranges.horizon, default=16, help="steps ahead the latent and chunk cover")
    p.add_argument("--width", type=ranges.int_in(1, 1024), default=32, help="channels of the WAM's convolutions")
    p.add_argument("--no-proprio", action="store_true", help="condition on the instruction only")
    p.add_argument("--view", action="append", metavar="VIEW=KEY",
                   help="dataset image key of a WAM view, repeatable (default: every camera of the dataset, "
                        "in its order; recorded in the WAM for precompute)")
    p.add_argument("--seed", type=ranges.seed, default=0)
    p.add_argument("--threads", type=ranges.threads, default=1, help="torch threads, at most the CPUs")

    p = cli.add("wam", _serve, "serve a tiny WAM over the Cosmos websocket protocol", group="serve")
    p.add_argument("wam_dir", metavar="WAM_DIR")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=ranges.port, default=8000)
    p.add_argument("--threads", type=ranges.threads, default=1, help="torch threads, at most the CPUs")
    p.add_argument("--timeout", type=ranges.seconds, default=30.0,
                   help="compute seconds per request, at most (then an error answer; the server stays up)")
    p.add_argument("--max-mb", type=ranges.megabytes, default=32.0,
                   help="MB of arrays per request, at most (a bigger frame is refused before it is read)")

    p = cli.add("precompute", _precompute, "run a frozen WAM over a dataset into a sharded prior cache")
    p.add_argument("dataset", metavar="DATASET")
    p.add_argument("--wam", required=True, metavar="WAM_DIR|ws://host:port")
    p.add_argument("--out", required=True, metavar="CACHE", type=output_path)
    p.add_argument("--batch-size", type=ranges.batch_size, default=32)
    engine.add_flags(p, workers="local: threads decoding episodes ahead of the one WAM; ray: WAM workers",
                     engine="ray: episodes on Ray workers, a WAM each (RAY_ADDRESS, else a local Ray)")
    p.add_argument("--episodes", type=ranges.episode_list, metavar="LIST", help="e.g. 0-9,12 (default: all)")
    p.add_argument("--view", action="append", metavar="VIEW=KEY",
                   help="dataset image key of a WAM view (default: the keys the WAM was trained with; another "
                        "mapping of those is refused)")
    p.add_argument("--image-orientation", choices=["upright", "rotated_180"], default="upright",
                   help="how the dataset stores its frames (flipped for the WAM when it expects otherwise)")
    p.add_argument("--shard-rows", type=ranges.positive_int, default=1024)
    p.add_argument("--in-flight", type=ranges.int_in(1, 256), default=4, help="requests kept on the wire to a server")
    p.add_argument("--retries", type=ranges.count(0, 100), default=3)
    p.add_argument("--overwrite", action="store_true",
                   help="replace what is at --out (never an input), e.g. a finished cache of another dataset")


def parse_episodes(text: str | None) -> list[int] | None:
    from wp_data.core.errors import UserError
    if not text:
        return None
    out: list[int] = []
    try:
        for part in text.split(","):
            a, _, b = part.partition("-")
            out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    except ValueError:
        raise UserError(f"--episodes {text!r}: expected a list like 0-9,12") from None
    return sorted(set(out))


def _train(args) -> int:
    from wp_data.cache.precompute import parse_views
    from wp_data.wam.tiny import TinyWamConfig
    from wp_data.wam.training import TrainOptions, format_figures, train

    cfg = TinyWamConfig(image_size=args.image_size, horizon=args.horizon, width=args.width)
    opts = TrainOptions(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed, threads=args.threads,
                        proprio=not args.no_proprio)
    figures = train(args.datasets, args.out, cfg, opts, parse_views(args.view), overwrite=args.overwrite)
    print(format_figures(figures))
    print(f"saved {args.out}/weights.safetensors, config.json, heldout.json, heldout.png")
    return 0


def _serve(args) -> int:
    from wp_data.serving.wam_server import serve_wam
    serve_wam(args.wam_dir, args.host, args.port, args.threads, timeout_s=args.timeout,
              max_bytes=int(args.max_mb * 1e6),
              ready=lambda port: print(f"serving WAM {args.wam_dir} on ws://{args.host}:{port}", flush=True))
    return 0


def _precompute(args) -> int:
    from wp_data.cache.precompute import PrecomputeOptions, parse_views, precompute

    opts = PrecomputeOptions(batch_size=args.batch_size,
                             episodes=parse_episodes(args.episodes), views=parse_views(args.view),
                             image_orientation=args.image_orientation, shard_rows=args.shard_rows,
                             in_flight=args.in_flight, retries=args.retries)
    m = precompute(args.dataset, args.wam, args.out, opts, overwrite=args.overwrite, executor=engine.executor(args))
    print(f"{args.out}: {m['rows']} rows, {m['index']['episodes']} episodes, {len(m['shards'])} shards "
          f"(WAM {m['wam']['name']} {str(m['wam']['weights_sha256'])[:12]})")
    return 0
