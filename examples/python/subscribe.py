"""Subscribes to an `sbw` daemon's torque, angle and status streams with the
iceoryx2 Python bindings (PyPI `iceoryx2` 0.10.0) and prints every sample
as a CSV row on stdout: a header `#<stream>,<field>,...` per stream, then
`<stream>,<value>,...` rows in the layout's order (floats in Python's
shortest round-trip form, so a reader recovers the exact f64).

    python subscribe.py --prefix sbw/default --for 10

It opens (or creates) the services with the settings of sbw_msg.py, so it
may start before the daemon and keeps receiving from a restarted one.
Exits after --for seconds, after --ticks torque samples, or with
--until-stopped once a status sample says the daemon stopped.
"""

import argparse
import sys
import time

import iceoryx2 as iox2

import sbw_msg


def fields(sample):
    return [getattr(sample, name) for name, _ in sample._fields_]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prefix", default="sbw/default")
    ap.add_argument("--for", dest="seconds", type=float, default=10.0)
    ap.add_argument("--ticks", type=int, default=0, help="stop after this many torque samples")
    ap.add_argument("--until-stopped", action="store_true", help="stop when the status says stopped")
    args = ap.parse_args()

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().name(iox2.NodeName.new("sbw-python")).create(iox2.ServiceType.Ipc)
    subs = {}
    for suffix in (sbw_msg.TORQUE, sbw_msg.ANGLE, sbw_msg.STATUS):
        service = sbw_msg.open_stream(node, iox2, args.prefix, suffix)
        subs[suffix] = service.subscriber_builder().create()
    samples = sbw_msg.open_events(node, iox2, args.prefix, sbw_msg.SAMPLES)
    listener = samples.listener_builder().create()

    out = sys.stdout
    for suffix, cls in sbw_msg.STREAMS.items():
        out.write("#" + ",".join([suffix] + [n for n, _ in cls._fields_]) + "\n")
    out.write("#ready\n")
    out.flush()

    end = time.monotonic() + args.seconds
    torque = 0
    stopped = False
    while time.monotonic() < end and (args.ticks == 0 or torque < args.ticks) and not stopped:
        # wake on the daemon's "new samples" event (at most 50 ms asleep)
        listener.timed_wait(iox2.Duration.from_millis(50))
        for suffix, sub in subs.items():
            while True:
                sample = sub.receive()
                if sample is None:
                    break
                data = sample.payload().contents
                out.write(",".join([suffix] + [repr(v) for v in fields(data)]) + "\n")
                if suffix == sbw_msg.TORQUE:
                    torque += 1
                if suffix == sbw_msg.STATUS and sbw_msg.STATE_NAMES[data.state] == "stopped":
                    stopped = True
        out.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
