"""Serve a trained policy over websockets for robot controllers (RoboCasa, CALVIN, MetaWorld, a real robot).

    python tools/serve_policy.py --checkpoint PATH [--host 127.0.0.1] [--port 8765] [--encoders DIR]
        [--device cpu|cuda] [--stats FILE]

Controllers connect with ``awam_dist.infer.client.PolicyClient``. The endpoint is
unauthenticated: keep the default loopback host, or reach a remote server through an SSH
tunnel; ``--host 0.0.0.0`` lets anyone who can reach the port drive the policy. Ctrl-C or SIGTERM stops it.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from awam_dist.infer.server import PolicyServer, policy_handler


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="checkpoint directory or exported model")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (loopback; any other is unauthenticated)")
    parser.add_argument("--port", type=int, default=8765, help="port to listen on (0: a free one)")
    parser.add_argument("--encoders", default=None, help="directory of the frozen encoders")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--stats", default=None, help="normalisation statistics file")
    parser.add_argument("--verbose", action="store_true", help="log every request")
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

    policy = load_policy(args.checkpoint, encoders=args.encoders, device=args.device, stats=args.stats)
    server = PolicyServer(policy_handler(policy), host=args.host, port=args.port)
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
