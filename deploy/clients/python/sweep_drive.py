#!/usr/bin/env python3
"""Drive a whole episode through sweep's Policy.Drive, with a simulated robot.

The robot lives in a `.room` file, simulated here; the server sees only what
the robot reports after each command (moved, bumped or turned), keeps the
belief map and pose, and answers with the next command. At the end both
sides' counts are printed, and they must agree.

    python3 sweep_drive.py --server 127.0.0.1:50061 kitchen.room
"""

import argparse
import json
import queue
import sys

import grpc

from room import Room, RoomError, Robot, HEADINGS
from stubs import PROTO_ROOT, int_in, load_stubs, open_channel, token_metadata


def drive(stub, pb, room, max_steps, timeout, metadata=()):
    """Runs one episode; returns the robot and the server's DriveEnd."""
    robot = Robot(room)
    outbox = queue.Queue()
    outbox.put(pb.DriveRequest(start=pb.DriveStart(
        max_steps=max_steps,
        start_heading=room.heading,
        free_cells=room.free_cells,
    )))

    def requests():
        while True:
            msg = outbox.get()
            if msg is None:
                return
            yield msg

    outcomes = {
        "moved": pb.OUTCOME_MOVED,
        "bumped": pb.OUTCOME_BUMPED,
        "turned": pb.OUTCOME_TURNED,
    }
    end = None
    try:
        for resp in stub.Drive(requests(), timeout=timeout, metadata=metadata):
            kind = resp.WhichOneof("kind")
            if kind == "command":
                c = resp.command
                what = robot.act(c.action)
                outbox.put(pb.DriveRequest(report=pb.DriveReport(step=c.step, outcome=outcomes[what])))
            elif kind == "end":
                end = resp.end
                break
    finally:
        outbox.put(None)
    if end is None:
        sys.exit("error: the server closed the session without an end")
    return robot, end


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("room", help="the .room file the simulated robot drives in")
    ap.add_argument("--server", default="127.0.0.1:50061", help="host:port of sweep serve")
    ap.add_argument("--max-steps", type=int_in(0, 2**32 - 1), default=1800,
                    help="episode length (default 1800; 0: the server's default)")
    ap.add_argument("--timeout", type=float, default=600, help="deadline of the whole episode, seconds")
    ap.add_argument("--proto", default=PROTO_ROOT, help="the directory holding sweep/v1/*.proto")
    ap.add_argument("--token-file", help="file holding the server's shared token (default: $SWEEP_TOKEN)")
    ap.add_argument("--tls-ca", help="PEM of the CA that signed the server's certificate: connect over TLS")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object")
    args = ap.parse_args()

    try:
        room = Room.read(args.room)
    except (OSError, RoomError) as e:
        sys.exit(f"error: {e}")
    pb, rpc = load_stubs(args.proto)
    with open_channel(args.server, args.tls_ca) as channel:
        stub = rpc.PolicyStub(channel)
        try:
            robot, end = drive(stub, pb, room, args.max_steps, args.timeout, token_metadata(args.token_file))
        except grpc.RpcError as e:
            sys.exit(f"error: {args.server}: {e.code().name}: {e.details()}")

    # What the server counted from the reports, against the simulator here.
    server = (
        end.steps,
        end.visited_cells,
        end.collisions,
        end.reason == pb.END_REASON_COMPLETE,
        round(end.coverage_percent, 6),
    )
    mine = (
        robot.steps,
        len(robot.visited),
        robot.collisions,
        robot.complete,
        round(robot.coverage_percent, 6),
    )
    result = {
        "room": room.name,
        "free_cells": room.free_cells,
        "steps": robot.steps,
        "visited_cells": len(robot.visited),
        "coverage_percent": robot.coverage_percent,
        "collisions": robot.collisions,
        "complete": robot.complete,
        "end_reason": pb.EndReason.Name(end.reason),
        "weights_version": end.weights_version,
        "server_agrees": server == mine,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"room        {room.name}: {room.rows}x{room.cols}, {room.free_cells} free cells, "
              f"base {room.base} facing {HEADINGS[room.heading]}")
        print(f"coverage    {robot.coverage_percent:.2f} % ({len(robot.visited)} of {room.free_cells} cells)")
        print(f"collisions  {robot.collisions}")
        print(f"steps       {robot.steps} ({'complete' if robot.complete else 'not complete'}, "
              f"{result['end_reason']})")
        print(f"weights     version {end.weights_version}")
        print(f"server      {'agrees' if server == mine else f'DISAGREES: steps, cells, collisions, complete, coverage = {server}'}")
    if server != mine:
        sys.exit(2)


if __name__ == "__main__":
    main()
