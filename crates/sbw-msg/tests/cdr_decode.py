"""Decodes sbw-msg CDR payloads with mcap-ros2-support's dynamic decoder,
built from our ros2msg schema text (the independent check of
crates/sbw-msg/tests/cdr_crosscheck.rs).

stdin, one message per line: schema_name TAB schema_text_hex TAB payload_hex
stdout, per message: one "name value" line per field in schema order
(floats as float.hex(), integers in decimal, byte arrays as hex), then
"reencoded <same|differs>" (mcap-ros2-support's encoder of the decoded
message against our bytes) and an empty line.
"""
import sys

from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic


def main() -> None:
    for line in sys.stdin:
        line = line.rstrip("\n")
        if not line:
            continue
        name, text_hex, payload_hex = line.split("\t")
        text = bytes.fromhex(text_hex).decode()
        payload = bytes.fromhex(payload_hex)
        decoded = generate_dynamic(name, text)[name](payload)
        for field in decoded.__slots__:
            v = getattr(decoded, field)
            if isinstance(v, float):
                s = v.hex()
            elif isinstance(v, int):
                s = str(v)
            else:
                s = bytes(v).hex()
            print(field, s)
        again = serialize_dynamic(name, text)[name](decoded)
        print("reencoded", "same" if again == payload else "differs " + again.hex())
        print()


main()
