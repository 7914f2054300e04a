"""The sweep.v1 stubs, generated from the checkout's .proto files at start."""

import argparse
import atexit
import importlib
import os
import shutil
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
PROTO_ROOT = os.path.normpath(os.path.join(HERE, "..", "..", "..", "proto", "proto"))


def int_in(lo, hi):
    """An argparse type: an integer in lo..=hi, or a usage error naming the range
    (protobuf would raise on a value its field cannot hold)."""
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer")
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} is not in {lo}..{hi}")
        return v
    return parse


def load_stubs(proto_root):
    """Generates the sweep.v1 stubs from the .proto files and imports them."""
    from grpc_tools import protoc

    out = tempfile.mkdtemp(prefix="sweep-stubs-")
    atexit.register(shutil.rmtree, out, ignore_errors=True)
    files = [os.path.join(proto_root, "sweep", "v1", f) for f in ("policy.proto",)]
    include = os.path.join(os.path.dirname(protoc.__file__), "_proto")
    rc = protoc.main(
        ["protoc", f"-I{proto_root}", f"-I{include}", f"--python_out={out}",
         f"--grpc_python_out={out}", *files]
    )
    if rc != 0:
        sys.exit(f"error: cannot compile the stubs from {proto_root}")
    # Regular packages, so that another `sweep` on the path cannot shadow them.
    for package in (os.path.join(out, "sweep"), os.path.join(out, "sweep", "v1")):
        open(os.path.join(package, "__init__.py"), "a").close()
    sys.path.insert(0, out)
    pb = importlib.import_module("sweep.v1.policy_pb2")
    rpc = importlib.import_module("sweep.v1.policy_pb2_grpc")
    return pb, rpc


def open_channel(server, tls_ca=None):
    """A channel to `server`, over TLS when `tls_ca` (a PEM file) is given."""
    import grpc

    if tls_ca:
        try:
            with open(tls_ca, "rb") as f:
                creds = grpc.ssl_channel_credentials(root_certificates=f.read())
        except OSError as e:
            sys.exit(f"error: {tls_ca}: {e.strerror}")
        return grpc.secure_channel(server, creds)
    return grpc.insecure_channel(server)


def token_metadata(token_file=None):
    """The `authorization` metadata for the shared token, if there is one."""
    token = None
    if token_file:
        # The first line that holds anything, as sweep reads it.
        try:
            with open(token_file, encoding="utf-8") as f:
                token = next((l.strip() for l in f if l.strip()), None)
        except (OSError, UnicodeDecodeError) as e:
            sys.exit(f"error: {token_file}: {getattr(e, 'strerror', None) or e}")
        if token is None:
            sys.exit(f"error: {token_file}: the token file is empty")
    else:
        token = os.environ.get("SWEEP_TOKEN", "").strip() or None
    return [("authorization", f"Bearer {token}")] if token else []
