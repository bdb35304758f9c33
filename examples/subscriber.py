"""Minimal telemetry subscriber: needs only eclipse-zenoh, msgpack and numpy.

Usage (with a system running, e.g. `pfc up`):

    python examples/subscriber.py --connect tcp/127.0.0.1:7447 --loop bench --stream residual -n 10 \\
        --credentials /tmp/pfc-up-.../credentials/observer.json   (the file `pfc up` prints)

Prints one line per message: frame, controller, coefficient version, the
scalar fields and the arrays' shapes. The format is documented in
docs/PROTOCOL.md; nothing here imports the project. `pol` comes in blocks of
frames: its line shows `frames[K]` and `modes[K, N, N//2+1]`, frame i of the
block being `frames[i]`.
"""

import argparse
import base64
import json
import os
import time

import msgpack
import numpy as np
import zenoh

SCHEMA_VERSION = 2


def array(m):
    """Rebuild a numpy array from its {"dtype", "shape", "data"} map."""
    return np.frombuffer(m["data"], dtype=np.dtype(m["dtype"])).reshape(m["shape"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447", help="endpoint from [zenoh].connect")
    ap.add_argument("--loop", default="bench", help="[zenoh].loop")
    ap.add_argument("--stream", default="residual", help="residual, pol, commands, timing, state, bench, or ** for all")
    ap.add_argument("--mode", default="peer", choices=["peer", "client"])
    ap.add_argument("-n", "--count", type=int, default=10, help="messages to print (0: forever)")
    ap.add_argument("--credentials", default=os.environ.get("PFC_CREDENTIALS"),
                    help="identity file (observer.json of the set `pfc up` prints; default $PFC_CREDENTIALS); "
                         "none: an unauthenticated session, for systems run with zenoh.auth = \"off\"")
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    connect, listen = [args.connect], ["tcp/127.0.0.1:0"] if args.mode == "peer" else []
    if args.credentials:
        # The system's links are mutually authenticated TLS plus Zenoh's user/password check
        # (docs/SECURITY.md). This example dials only: it holds no dictionary to admit anyone.
        ident = json.load(open(args.credentials))
        b64 = {k: base64.b64encode(ident[k].encode()).decode() for k in ("ca_pem", "cert_pem", "key_pem")}
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": ident["user"], "password": ident["password"]}))
        conf.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate_base64": b64["ca_pem"], "enable_mtls": True,
            "connect_certificate_base64": b64["cert_pem"], "connect_private_key_base64": b64["key_pem"]}))
        connect = ["tls/" + e[4:] if e.startswith("tcp/") else e for e in connect]
        listen = []
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    # an unsecured peer must be reachable by the other peers (they do not forward for each other)
    conf.insert_json5("listen/endpoints", json.dumps(listen))

    key = f"pfc/{args.loop}/telemetry/{args.stream}"
    seen = 0
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(256))
        try:
            while args.count <= 0 or seen < args.count:
                sample = sub.try_recv()  # never call Zenoh from a callback; poll a channel
                if sample is None:
                    time.sleep(0.001)
                    continue
                m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
                if m.get("schema") != SCHEMA_VERSION or m.get("type") != "telemetry":
                    print(f"{sample.key_expr}: not a schema-{SCHEMA_VERSION} telemetry message, skipped")
                    continue
                arrays = {name: array(a) for name, a in m.get("arrays", {}).items()}
                header = {"schema", "type", "stream", "frame", "t_ns", "controller", "version", "arrays"}
                scalars = {k: v for k, v in m.items() if k not in header}
                shapes = " ".join(f"{k}{list(a.shape)}:{a.dtype}" for k, a in arrays.items())
                print(f"{m['stream']} frame={m['frame']} controller={m['controller']} version={m['version']} "
                      f"{scalars} {shapes}", flush=True)
                seen += 1
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
