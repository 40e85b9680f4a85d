"""Regenerate the sample bags of bags/samples/ (see bags/README.md):

    .venv/bin/python bags/make_samples.py

Runs ``ehs-ros run`` (plant, controller and recorder over ROS 2, lockstep at 1 kHz) for the
three 3-SMC laws on the paper's scenario 2 for 3 s (from msgs_config/, so that the bags name the
plant file relative to it, not by this machine's absolute path), then rewrites each MCAP file with zstd
chunk compression (the same records, byte for byte: schemas, channels, messages with their log
and publish times and sequence numbers, metadata and attachments; only the chunks are
compressed, which every MCAP reader undoes) so that the three bags stay well under 5 MB.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
LAWS = ("levant", "quasi_continuous", "optimal_reaching")
SCENARIO = "2"
DURATION_S = 3.0


def compress_mcap(path: Path) -> None:
    """Rewrite ``path`` in place with zstd-compressed chunks, every record kept."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    tmp = path.with_suffix(".mcap.tmp")
    with path.open("rb") as source, tmp.open("wb") as target:
        reader = make_reader(source)
        header = reader.get_header()
        summary = reader.get_summary()
        writer = Writer(target, compression=CompressionType.ZSTD)
        writer.start(profile=header.profile, library=header.library)
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {cid: writer.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), c.metadata)
                    for cid, c in summary.channels.items()}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                               message.sequence)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, record.metadata)
        for record in reader.iter_attachments():
            writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
        writer.finish()
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE / "samples", help="directory of the sample bags")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for law in LAWS:
        bag = args.out / f"{law}-s{SCENARIO}"
        if bag.exists():
            shutil.rmtree(bag)
        cmd = [sys.executable, "-m", "ehs_ros.cli", "run", "--law", law, "--scenario", SCENARIO,
               "--duration", str(DURATION_S), "--mode", "lockstep", "--out", str(bag), "--no-figure"]
        print("+", " ".join(cmd[2:]), flush=True)
        # From msgs_config/: the nodes find plant_table1.yaml there by its name, so the bag records
        # parameters_file as "plant_table1.yaml", not this machine's absolute path.
        subprocess.run(cmd, check=True, cwd=HERE.parent / "msgs_config")
        shutil.rmtree(bag.parent / f"{bag.name}.logs", ignore_errors=True)
        for mcap in sorted(bag.glob("*.mcap")):
            compress_mcap(mcap)
    total = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
    print(f"sample bags in {args.out}: {total / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
