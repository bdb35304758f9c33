"""Minimal telemetry subscriber: needs only eclipse-zenoh, msgpack and numpy.

Usage (with a system running, e.g. `pfc up`):

    python examples/subscriber.py --connect tcp/127.0.0.1:7447 --loop bench --stream residual -n 10

Prints one line per message: frame, controller, coefficient version, the
scalar fields and the arrays' shapes. The format is documented in
docs/PROTOCOL.md; nothing here imports the project. `pol` comes in blocks of
frames: its line shows `frames[K]` and `modes[K, N, N//2+1]`, frame i of the
block being `frames[i]`.
"""

import argparse
import json
import time

import msgpack
import numpy as np
import zenoh

SCHEMA_VERSION = 1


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
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    # a peer must be reachable by the other peers (they do not forward for each other)
    conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"] if args.mode == "peer" else []))
    conf.insert_json5("scouting/multicast/enabled", "false")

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
