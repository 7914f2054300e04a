#!/usr/bin/env python3
"""Ask sweep's Policy.Act for one action, and print the answer or the refusal.

The observation is the 9x9 window (81 cells: -1 unknown, 0 free, 1 obstacle,
2 base; row by row, in the served network's view) and the elapsed fraction
of the episode. By default: everything unknown but the robot on its base.

    python3 sweep_act.py --server 127.0.0.1:50061 --time 0.1 --set 31=1
    python3 sweep_act.py --cells 80          # refused: INVALID_ARGUMENT
"""

import argparse
import sys

import grpc

from stubs import PROTO_ROOT, int_in, load_stubs, open_channel, token_metadata

ACTIONS = ["forward", "left", "right"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", default="127.0.0.1:50061", help="host:port of sweep serve")
    ap.add_argument("--cells", type=int_in(0, 1 << 20), default=81,
                    help="how many cells to send (81 is right)")
    ap.add_argument("--set", action="append", default=[], metavar="I=V",
                    help="cell I (0..80, row by row) gets value V; repeatable")
    ap.add_argument("--time", type=float, default=0.0, help="t / max_steps; 'nan' and 'inf' are sent as given")
    ap.add_argument("--proto", default=PROTO_ROOT, help="the directory holding sweep/v1/*.proto")
    ap.add_argument("--token-file", help="file holding the server's shared token (default: $SWEEP_TOKEN)")
    ap.add_argument("--tls-ca", help="PEM of the CA that signed the server's certificate: connect over TLS")
    args = ap.parse_args()

    cells = [-1] * args.cells
    if args.cells > 40:
        cells[40] = 2
    for s in args.set:
        i, _, v = s.partition("=")
        try:
            index = int(i)
            if index < 0:
                # Python would count it from the end: refuse it instead.
                raise IndexError(index)
            value = int(v)
            if not -(2**31) <= value < 2**31:
                # The field is sint32: protobuf would raise on it.
                sys.exit(f"error: --set {s}: {value} does not fit a cell (a 32-bit integer)")
            cells[index] = value
        except (ValueError, IndexError):
            sys.exit(f"error: --set {s}: expected I=V with I in 0..{args.cells - 1}")
    pb, rpc = load_stubs(args.proto)
    with open_channel(args.server, args.tls_ca) as channel:
        stub = rpc.PolicyStub(channel)
        try:
            r = stub.Act(
                pb.ActRequest(observation=pb.Observation(cells=cells, time=args.time)),
                timeout=10,
                metadata=token_metadata(args.token_file),
            )
        except grpc.RpcError as e:
            sys.exit(f"{e.code().name}: {e.details()}")
    q = ", ".join(f"{a} {v:.4f}" for a, v in zip(ACTIONS, r.q_values))
    print(f"{ACTIONS[r.action]} (Q: {q}; weights version {r.weights_version})")


if __name__ == "__main__":
    main()
