"""A Foxglove WebSocket client written from the protocol description
(foxglove.websocket.v1, which the foxglove SDK's server negotiates under
its new name foxglove.sdk.v1, same messages), independent of the foxglove
crate: connects to
the bridge, waits for the advertisement of the three sbw channels,
subscribes to them, and decodes each binary message-data frame (opcode
0x01: u32 subscription id, u64 log time, payload, little-endian) with
mcap-ros2-support's CDR decoder built from the advertised ros2msg schema.

argv: URL, the number of /sbw/torque messages with flags == 2 (the second
publisher session) after which to stop.
stdout, one JSON object a line: {"advertised": [...channels...]}, then per
message {"topic", "log_time", "fields": {name: value}}; floats are written
as float.hex() strings, so the comparison is bit-exact.
"""
import asyncio
import json
import struct
import sys

import websockets
from mcap_ros2._dynamic import generate_dynamic

TOPICS = ["/sbw/torque", "/sbw/angle", "/sbw/status"]


def out(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def plain(v):
    return v.hex() if isinstance(v, float) else v


async def main(url, want_second):
    async with websockets.connect(
        url, subprotocols=["foxglove.sdk.v1"], max_size=None, close_timeout=1
    ) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1", ws.subprotocol
        channels = {}
        while set(TOPICS) - {c["topic"] for c in channels.values()}:
            msg = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    for c in m["channels"]:
                        channels[c["id"]] = c
        ours = [c for c in channels.values() if c["topic"] in TOPICS]
        out({"advertised": ours})
        decoders = {}
        subs = []
        for i, c in enumerate(ours, start=1):
            assert c["encoding"] == "cdr", c
            assert c["schemaEncoding"] == "ros2msg", c
            decoders[i] = (
                c["topic"],
                generate_dynamic(c["schemaName"], c["schema"])[c["schemaName"]],
            )
            subs.append({"id": i, "channelId": c["id"]})
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        second = 0
        while second < want_second:
            msg = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(msg, str) or msg[0] != 0x01:
                continue
            sub, log_time = struct.unpack_from("<IQ", msg, 1)
            topic, decode = decoders[sub]
            d = decode(msg[13:])
            fields = {k: plain(getattr(d, k)) for k in d.__slots__}
            out({"topic": topic, "log_time": log_time, "fields": fields})
            if topic == "/sbw/torque" and fields["flags"] == 2:
                second += 1


asyncio.run(main(sys.argv[1], int(sys.argv[2])))
