"""Zenoh transport latency on this machine: through the router versus peer to peer.

Starts real processes (a router, a publisher, a subscriber) on loopback and sends
a robot's per-step payload (an encoded Pose) at 100 Hz; prints the
p50/p99 one-way latency of both topologies and their ratio. This is the baseline
for the per-edge latencies ``fdi up`` reports (which add Python work and a busy
2-core machine running six processes).

    .venv/bin/python -m fdi.bench.transport [--messages 1000]
"""

from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys
import threading
import time

import numpy as np


def publisher(endpoint: str, mode: str, n: int, raw_bytes: int = 0) -> None:
    from fdi.protocol.codec import encode
    from fdi.protocol.messages import Pose
    from fdi.protocol.transport import client_config, open_session, router_config

    conf = client_config(endpoint) if mode == "client" else router_config(endpoint)
    if mode == "peer":
        conf = _peer(listen=endpoint)
    with open_session(conf) as s:
        pub = s.declare_publisher("bench/step")
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        sys.stdin.readline()  # the subscriber is up
        pad = b"\0" * max(0, raw_bytes - 8)
        for k in range(n):
            if raw_bytes:  # bare zenoh: the send time in 8 bytes, then padding to the size asked for
                pub.put(struct.pack("<d", time.time()) + pad)
            else:
                x = (0.1, 0.2, 0.3, 0.4)
                msg = Pose("m", k, k * 0.01, x, (0.0, 0.1), x, (0.0, 0.1))
                pub.put(encode(msg, k, time.time()))
            time.sleep(0.01)  # pacing at 100 Hz, like a robot


def subscriber(endpoint: str, mode: str, n: int, raw_bytes: int = 0) -> None:
    from fdi.protocol.codec import decode
    from fdi.protocol.transport import client_config, open_session

    lat: list[float] = []
    done = threading.Event()

    def on(sample) -> None:  # type: ignore[no-untyped-def]
        data = sample.payload.to_bytes()
        sent = struct.unpack_from("<d", data)[0] if raw_bytes else decode(data).send_time
        lat.append(time.time() - sent)
        if len(lat) >= n:
            done.set()

    conf = client_config(endpoint) if mode == "client" else _peer(connect=endpoint)
    with open_session(conf) as s:
        sub = s.declare_subscriber("bench/step", on)
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        done.wait(60)
        sub.undeclare()
    a = np.asarray(lat) * 1e3
    sys.stdout.write(
        json.dumps({"n": len(a), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}) + "\n"
    )


def _peer(listen: str | None = None, connect: str | None = None):  # type: ignore[no-untyped-def]
    import zenoh

    conf = {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    if listen:
        conf["listen"] = {"endpoints": [listen]}
    if connect:
        conf["connect"] = {"endpoints": [connect]}
    return zenoh.Config.from_json5(json.dumps(conf))


def measure(topology: str, n: int, raw_bytes: int = 0) -> dict[str, float]:
    from fdi.deploy import processes
    from fdi.protocol.transport import free_endpoint

    ep = free_endpoint()
    started = []
    try:
        if topology == "router":
            router = subprocess.Popen(
                [sys.executable, "-m", "fdi.cli", "router", "--listen", ep, "--fleet", "bench"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                start_new_session=True,
            )
            started.append(router)
            assert router.stderr is not None
            for line in router.stderr:
                if "router ready" in line:
                    break
        mode = "client" if topology == "router" else "peer"
        me = [
            sys.executable,
            "-m",
            "fdi.bench.transport",
            "--endpoint",
            ep,
            "--mode",
            mode,
            "--raw-bytes",
            str(raw_bytes),
        ]
        pub = subprocess.Popen(
            [*me, "--role", "pub", "--messages", str(n)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        started.append(pub)
        assert pub.stdout is not None and pub.stdin is not None
        assert pub.stdout.readline().strip() == "ready"
        sub = subprocess.Popen(
            [*me, "--role", "sub", "--messages", str(n)],
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        started.append(sub)
        assert sub.stdout is not None
        assert sub.stdout.readline().strip() == "ready"
        time.sleep(0.5)  # let the subscription reach the publisher before the first put
        pub.stdin.write("go\n")
        pub.stdin.flush()
        result: dict[str, float] = json.loads(sub.stdout.readline())
        return result
    finally:
        for p in started:
            processes.stop(processes.Child("bench", (), p))  # type: ignore[arg-type]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--messages", type=int, default=1000)
    ap.add_argument("--raw-bytes", type=int, default=0, help="bare zenoh payloads of this size, no codec")
    ap.add_argument("--topology", choices=("both", "router", "peer"), default="both")
    ap.add_argument("--json", action="store_true", help="print {p50, p99, n} of the one topology asked for")
    ap.add_argument("--role", choices=("pub", "sub"), help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--mode", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "pub":
        publisher(args.endpoint, args.mode, args.messages, args.raw_bytes)
        return
    if args.role == "sub":
        subscriber(args.endpoint, args.mode, args.messages, args.raw_bytes)
        return
    if args.json:
        if args.topology == "both":
            ap.error("--json needs --topology router or peer")
        print(json.dumps(measure(args.topology, args.messages, args.raw_bytes)))
        return
    p2p = measure("peer", args.messages)
    rtr = measure("router", args.messages)
    print(f"{args.messages} messages at 100 Hz, ~200-byte msgpack payload, loopback")
    print(f"  peer to peer : p50 {p2p['p50']:.3f} ms  p99 {p2p['p99']:.3f} ms")
    print(f"  via router   : p50 {rtr['p50']:.3f} ms  p99 {rtr['p99']:.3f} ms")
    print(f"  router / p2p : p50 x{rtr['p50'] / p2p['p50']:.2f}")


if __name__ == "__main__":
    main()
