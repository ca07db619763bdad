"""TensorBoard event files, written from tensorboard's protocol buffers and google-crc32c.

The file is TensorBoard's record format (TFRecord): per record its length
(``uint64``), the masked CRC-32C of the length, the serialised ``Event``, and
the masked CRC-32C of that, little-endian. The checksums come from
``google-crc32c`` (C). tensorboard's own record writer frames the records
the same way, but importing it imports its whole ``tensorboard.summary``
package: 215 ms against 28 ms for the protocol buffers and google-crc32c, in
a main command whose warm run takes 2.4 s; and its checksum is pure Python,
28 ms for the paper's run's 452 events (210 KB) against 0.4 ms
(``python -m benchmarks.event_files``, 2026-12-24). The summaries are
built as ``torch.utils.tensorboard.summary`` builds them (scalars, text,
custom scalar layouts, hparams), so TensorBoard reads them in the same tabs.
"""

from __future__ import annotations

import itertools
import os
import socket
import struct
import time
from pathlib import Path

import google_crc32c


def masked_crc32c(data: bytes) -> int:
    """TFRecord's checksum of ``data``: its CRC-32C, rotated and offset (the "mask")."""
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def record(data: bytes) -> bytes:
    """``data`` framed as one TFRecord."""
    length = struct.pack("<Q", len(data))
    return (length + struct.pack("<I", masked_crc32c(length)) + data
            + struct.pack("<I", masked_crc32c(data)))


_counter = itertools.count()  # this process's files made in one second: distinct names


class EventFile:
    """A new event file in ``directory``; :meth:`write` appends events to it, in order.

    Named as tensorboard names its files (``events.out.tfevents.<second>.<host>.<pid>.<n>``:
    TensorBoard reads a run's files in name order). ``purge_step``: as
    ``SummaryWriter(purge_step=...)``, a restart at that step, which hides
    the run's events at that step and later written before it.
    """

    def __init__(self, directory, purge_step: int | None = None):
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog, SourceMetadata

        name = (f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}."
                f"{os.getpid()}.{next(_counter)}")
        self.path = Path(directory) / name
        self._file = open(self.path, "wb")
        first = [Event(wall_time=time.time(), file_version="brain.Event:2",
                       source_metadata=SourceMetadata(writer="torchadp"))]
        if purge_step is not None:
            first.append(Event(step=purge_step, wall_time=time.time(),
                               session_log=SessionLog(status=SessionLog.START)))
        self.write(first)

    def write(self, events) -> None:
        """Append ``events`` (``Event`` protocol buffers) and flush the file."""
        self._file.write(b"".join(record(event.SerializeToString()) for event in events))
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def event(summary, step: int, walltime: float):
    """An ``Event`` holding ``summary`` at ``step``, logged at ``walltime``."""
    from tensorboard.compat.proto.event_pb2 import Event

    return Event(wall_time=walltime, step=step, summary=summary)


def scalars(metrics: dict):
    """One ``Summary`` of every ``tag: value`` of ``metrics`` (each a float)."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    return Summary(value=[Summary.Value(tag=tag, simple_value=float(v))
                          for tag, v in metrics.items()])


def _plugin(name: str, content: bytes = b""):
    from tensorboard.compat.proto.summary_pb2 import SummaryMetadata

    return SummaryMetadata(plugin_data=SummaryMetadata.PluginData(plugin_name=name,
                                                                  content=content))


def _strings(*values: bytes, shape=()):
    from tensorboard.compat.proto.tensor_pb2 import TensorProto
    from tensorboard.compat.proto.tensor_shape_pb2 import TensorShapeProto

    return TensorProto(dtype="DT_STRING", string_val=list(values),
                       tensor_shape=TensorShapeProto(dim=[TensorShapeProto.Dim(size=s)
                                                          for s in shape]))


def text(tag: str, value: str):
    """The *Text* tab's ``Summary`` of ``value`` under ``tag`` (``add_text``'s)."""
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.plugins.text.plugin_data_pb2 import TextPluginData

    return Summary(value=[Summary.Value(
        tag=tag + "/text_summary", metadata=_plugin("text", TextPluginData(version=0)
                                                    .SerializeToString()),
        tensor=_strings(value.encode("utf_8"), shape=(1,)))])


def custom_scalars(layout: dict):
    """The *Custom Scalars* tab's layout, ``{category: {title: tags}}`` (multiline charts)."""
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.plugins.custom_scalar import layout_pb2

    categories = [layout_pb2.Category(title=category, chart=[
        layout_pb2.Chart(title=title, multiline=layout_pb2.MultilineChartContent(tag=tags))
        for title, tags in charts.items()]) for category, charts in layout.items()]
    return Summary(value=[Summary.Value(
        tag="custom_scalars__config__", metadata=_plugin("custom_scalars"),
        tensor=_strings(layout_pb2.Layout(category=categories).SerializeToString()))])


def hparams(params: dict, metrics: dict) -> list:
    """The *HParams* tab's three summaries: the experiment, the session's start and its end.

    ``params`` values are numbers (booleans among them, as torch's ``hparams``
    takes them) or strings; ``metrics`` names the metrics' tags.
    """
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.plugins.hparams import api_pb2
    from tensorboard.plugins.hparams.plugin_data_pb2 import (
        HParamsPluginData,
        SessionEndInfo,
        SessionStartInfo,
    )

    start, infos = SessionStartInfo(), []
    for name, value in params.items():
        if isinstance(value, (int, float)):
            start.hparams[name].number_value = value
            kind = "DATA_TYPE_FLOAT64"
        else:
            start.hparams[name].string_value = str(value)
            kind = "DATA_TYPE_STRING"
        infos.append(api_pb2.HParamInfo(name=name, type=api_pb2.DataType.Value(kind)))
    experiment = api_pb2.Experiment(hparam_infos=infos, metric_infos=[
        api_pb2.MetricInfo(name=api_pb2.MetricName(tag=tag)) for tag in metrics])
    end = SessionEndInfo(status=api_pb2.Status.Value("STATUS_SUCCESS"))
    return [Summary(value=[Summary.Value(tag=f"_hparams_/{tag}", metadata=_plugin(
        "hparams", HParamsPluginData(version=0, **{field: content}).SerializeToString()))])
        for tag, field, content in (("experiment", "experiment", experiment),
                                    ("session_start_info", "session_start_info", start),
                                    ("session_end_info", "session_end_info", end))]
