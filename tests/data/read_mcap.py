"""Reads an MCAP file with the Python `mcap` package (an independent reader: Foxglove's Python
implementation, not the Rust crate that wrote the file) and prints what tests/mcap.rs checks, as
one JSON object:

  channels: topic -> {count, schema_name, schema_encoding, message_encoding, monotonic,
                      first_seq, last_seq, keys_match_schema, log_is_pub, seq_is_tick}
  statistics: topic -> the message count of the file's own statistics record
  metadata: name -> the metadata record's fields
  attachments: the attachments' names

Every message is decoded as JSON, and its top-level keys are compared with its schema's
properties (the serde form and the schemars schema must agree).

Usage: python3 read_mcap.py FILE.mcap
"""

import json
import sys

from mcap.reader import make_reader


def main(path):
    channels = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            c = channels.setdefault(
                channel.topic,
                {
                    "count": 0,
                    "schema_name": schema.name,
                    "schema_encoding": schema.encoding,
                    "message_encoding": channel.message_encoding,
                    "monotonic": True,
                    "first_seq": message.sequence,
                    "last_seq": message.sequence,
                    "keys_match_schema": True,
                    "log_is_pub": True,
                    "seq_is_tick": True,
                    "_last_log": None,
                    "_props": set(json.loads(schema.data)["properties"]),
                },
            )
            c["count"] += 1
            if c["_last_log"] is not None and message.log_time < c["_last_log"]:
                c["monotonic"] = False
            c["_last_log"] = message.log_time
            c["last_seq"] = message.sequence
            d = json.loads(message.data)
            if set(d) != c["_props"]:
                c["keys_match_schema"] = False
            h = d.get("h")
            if h is not None:
                c["log_is_pub"] &= message.log_time == h["t_pub_ns"]
                c["seq_is_tick"] &= message.sequence == h["seq"]
            elif "tick" in d:
                c["seq_is_tick"] &= message.sequence == d["tick"]
            else:  # a gain set: its version
                c["seq_is_tick"] &= message.sequence == d["version"]
        summary = reader.get_summary()
        # Channels with no message appear in the summary only.
        for ch in summary.channels.values():
            if ch.topic not in channels:
                s = summary.schemas[ch.schema_id]
                channels[ch.topic] = {
                    "count": 0,
                    "schema_name": s.name,
                    "schema_encoding": s.encoding,
                    "message_encoding": ch.message_encoding,
                }
        stats = {
            summary.channels[i].topic: n
            for i, n in summary.statistics.channel_message_counts.items()
        }
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = [a.name for a in reader.iter_attachments()]
    for c in channels.values():
        c.pop("_last_log", None)
        c.pop("_props", None)
    print(
        json.dumps(
            {
                "channels": channels,
                "statistics": stats,
                "metadata": metadata,
                "attachments": attachments,
            },
            sort_keys=True,
        )
    )


if __name__ == "__main__":
    main(sys.argv[1])
