"""Serve a trained policy over openpi's websocket protocol for robot controllers and simulator harnesses.

    python tools/serve_policy.py --checkpoint BUNDLE_OR_CHECKPOINT [--host 127.0.0.1] [--port 8765]
        [--dataset NAME] [--encoders DIR] [--device cpu|cuda] [--stats FILE] [--world-steps 35 ...]

``--checkpoint`` is a policy bundle (``tools/export.py --bundle``: everything it needs is in
it), a run or checkpoint directory, or an exported ``.safetensors`` file. Clients are openpi's
``WebsocketClientPolicy`` or ``awam_dist.infer.client.PolicyClient`` (docs/serving.md); each
connection first receives the policy's metadata (frame shape, state size, action shape, control
rate, sampler settings, data set, model and step). ``GET /healthz`` on the same port answers
200. ``--dataset`` picks the data set whose statistics (de-)normalise state and actions,
needed when the statistics cover several. Sampler options given here replace the bundle's or
the run's defaults.

The endpoint is unauthenticated: keep the default loopback host, or reach a remote server
through an SSH tunnel; ``--host 0.0.0.0`` lets anyone who can reach the port drive the policy.
Ctrl-C or SIGTERM stops it.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from dataclasses import replace

from awam_dist.infer.server import PolicyServer, policy_handler


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from awam_dist.infer.sampler import add_sampler_arguments

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="policy bundle, run or checkpoint directory, or export")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (loopback; any other is unauthenticated)")
    parser.add_argument("--port", type=int, default=8765, help="port to listen on (0: a free one)")
    parser.add_argument("--dataset", default=None, help="data set whose statistics apply (default: the only one)")
    parser.add_argument("--encoders", default=None, help="directory of the frozen encoders")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--stats", default=None, help="normalisation statistics file")
    parser.add_argument("--verbose", action="store_true", help="log every request")
    add_sampler_arguments(parser)
    return parser.parse_args(argv)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    signal.signal(signal.SIGTERM, _interrupt)  # `kill`, docker stop: the same clean stop as Ctrl-C
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # websockets logs each frame at DEBUG and repeats our "listening" line at INFO.
    logging.getLogger("websockets").setLevel(logging.INFO if args.verbose else logging.WARNING)
    from awam_dist.infer.policy import load_policy
    from awam_dist.infer.sampler import sampler_overrides

    try:
        policy = load_policy(args.checkpoint, encoders=args.encoders, device=args.device, stats=args.stats,
                             dataset=args.dataset)
        policy.sampler = replace(policy.sampler, **sampler_overrides(args))
        policy.sampler.check()
    except ValueError as exc:  # a bundle, statistics, checkpoint or sampler problem: named, without a traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    server = PolicyServer(policy_handler(policy), host=args.host, port=args.port, metadata=policy.metadata())
    try:
        server.start()
        print(f"serving {args.checkpoint} on {server.url} (Ctrl-C stops)", flush=True)
        server.serve_forever()
    except KeyboardInterrupt:  # serve_forever handles its own; this covers a Ctrl-C just before it
        pass
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
