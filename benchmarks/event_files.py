"""What writing a run's TensorBoard events costs: torchadp's framing beside tensorboard's writer.

    python -m experiments.na2014 && python -m benchmarks.event_files runs/na2014/tb

Reads the events of the run's event files and writes them again, in memory,
by :mod:`torchadp.monitor.events` (google-crc32c) and by tensorboard's own
``RecordWriter`` (pure-Python CRC-32C), checking the bytes agree; then times,
in fresh processes, importing each (with torch and torchadp imported first, as a
run has them).
Prints the best of five writes and the median of three imports, in ms.
"""

from __future__ import annotations

import argparse
import io
import statistics
import subprocess
import sys
import time
from pathlib import Path

#: what each imports beyond what a run has imported already (torch, torchadp); both need the
#: protocol buffers of an event
PROTOS = "from tensorboard.compat.proto.event_pb2 import Event"
IMPORTS = {
    "torchadp.monitor.events": f"import google_crc32c; {PROTOS}",
    "tensorboard RecordWriter": "from tensorboard.summary.writer.record_writer import "
                                f"RecordWriter; {PROTOS}",
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.event_files",
                                description=__doc__.split("\n")[0])
    p.add_argument("logdir", type=Path, nargs="?", default=Path("runs/na2014/tb"))
    args = p.parse_args(argv)
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader
    from tensorboard.summary.writer.record_writer import RecordWriter

    from torchadp.monitor import events

    files = sorted(args.logdir.rglob("events.out.tfevents.*"))
    if not files:
        p.error(f"no event files under {args.logdir}: run python -m experiments.na2014 first")
    data = [e.SerializeToString() for f in files for e in LegacyEventFileLoader(str(f)).Load()]

    def theirs():
        out = io.BytesIO()
        writer = RecordWriter(out)
        for d in data:
            writer.write(d)
        return out.getvalue()

    def ours():
        return b"".join(events.record(d) for d in data)

    assert ours() == theirs(), "the two framings differ"
    print(f"{len(data)} events, {sum(map(len, data))} bytes, from {len(files)} files")
    for name, write in (("torchadp.monitor.events", ours), ("tensorboard RecordWriter", theirs)):
        times = []
        for _ in range(5):
            start = time.perf_counter()
            write()
            times.append(time.perf_counter() - start)
        code = f"import time, torch, torchadp; s = time.perf_counter(); {IMPORTS[name]}; " \
               f"print(time.perf_counter() - s)"
        imports = [float(subprocess.run([sys.executable, "-c", code], capture_output=True,
                                        text=True, check=True).stdout) for _ in range(3)]
        print(f"{name}: write {min(times) * 1e3:.1f} ms, "
              f"import {statistics.median(imports) * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
