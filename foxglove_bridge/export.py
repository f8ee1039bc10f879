"""``fdi export``: a recording rewritten in encodings Foxglove decodes, at the recording's own log times.

A recording holds msgpack payloads as they travelled (``fdi.recorder.format``),
which Foxglove cannot decode. The export reads it with the project's reader
(``fdi.recorder.reader``: a closed file through its index, a cut one record by
record), decodes each payload as every receiver does (``fdi.protocol.receive``)
and logs it on the channels of :class:`fdi.foxglove_bridge.channels.FleetChannels`
with foxglove-sdk's MCAP writer, at the message's original log time.

The recording holds no thresholds; the bands channel is written when a thresholds
file is given, or found beside the recording (``thresholds.json`` in a run folder).
The run's metadata goes along as ``fdi.run`` (not ``fdi``: the export is not a
recording the project's reader would take).

Measured against writing the same channels as JSON by hand with the ``mcap``
library: ``benchmarks/foxglove_export.py`` (README, Foxglove).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import foxglove

from fdi.diagnoser.thresholds import load as load_thresholds
from fdi.errors import RecordingError
from fdi.foxglove_bridge.channels import Band, FleetChannels, bands_of
from fdi.protocol.codec import RejectCounter
from fdi.protocol.receive import receive
from fdi.recorder.format import RUN_METADATA
from fdi.recorder.reader import Recording, iter_messages, read_recording

__all__ = [
    "EXPORT_METADATA", "THRESHOLDS_BESIDE", "ExportResult", "default_output", "export", "find_thresholds",
    "recording_bands",
]  # fmt: skip

#: The metadata record of an export holding the run header.
EXPORT_METADATA = RUN_METADATA + ".run"
#: The thresholds file a run folder holds beside its recording (when ``fdi up`` calibrated).
THRESHOLDS_BESIDE = "thresholds.json"


@dataclass(slots=True)
class ExportResult:
    """What an export wrote.

    ``topics`` counts the messages per Foxglove topic, ``source`` the payloads per
    key of the recording, ``rejected`` those that did not decode (not exported);
    ``thresholds`` is the file the bands came from (None: no bands).
    """

    output: Path
    topics: dict[str, int] = field(default_factory=dict)
    source: dict[str, int] = field(default_factory=dict)
    rejected: int = 0
    thresholds: Path | None = None
    seconds: float = 0.0

    @property
    def messages(self) -> int:
        return sum(self.topics.values())

    def describe(self) -> str:
        """One line on what was written (``fdi export`` prints it)."""
        bands = f"bands from {self.thresholds}" if self.thresholds else "no thresholds given or beside it: no bands"
        return (
            f"wrote {self.output}: {self.messages} messages on {len(self.topics)} Foxglove channels from "
            f"{sum(self.source.values())} recorded payloads ({self.rejected} that did not decode left out; {bands}) "
            f"in {self.seconds:.2f} s"
        )


def default_output(recording: Path) -> Path:
    """``run/recording.mcap`` -> ``run/recording.foxglove.mcap``."""
    return recording.with_name(recording.stem + ".foxglove.mcap")


def find_thresholds(recording: Path) -> Path | None:
    """The thresholds file beside a recording, if its run folder has one."""
    beside = recording.parent / THRESHOLDS_BESIDE
    return beside if beside.is_file() else None


def recording_bands(
    rec: Recording, recording: Path, thresholds: str | Path | None
) -> tuple[Path | None, dict[str, dict[str, Band]] | None]:
    """The thresholds file an export of ``recording`` takes its bands from (``thresholds``, else the one beside
    it), and the bands (:func:`~fdi.foxglove_bridge.channels.bands_of`); ``(None, None)`` without either."""
    path = Path(thresholds) if thresholds is not None else find_thresholds(recording)
    if path is None:
        return None, None
    return path, bands_of(load_thresholds(path, rec.scenario.ids), rec.scenario.diagnoser.sigma)


def export(recording: str | Path, output: str | Path, thresholds: str | Path | None = None) -> ExportResult:
    """Write the Foxglove channels of ``recording`` to ``output`` (overwritten).

    Parameters
    ----------
    recording : an fdi recording, properly closed or cut short.
    output : the MCAP file to write; must not be the recording itself.
    thresholds : a thresholds file for the bands; None: ``thresholds.json`` beside the recording, if any.

    Returns
    -------
    ExportResult
        Counts per topic and per source key, rejections, the thresholds used.

    Raises
    ------
    RecordingError
        If the recording cannot be read or the output is the recording.
    ThresholdsError
        If the thresholds file is invalid or for another fleet.
    """
    src, dst = Path(recording), Path(output)
    if dst.exists() and dst.resolve() == src.resolve():
        raise RecordingError(f"{dst}: the export would overwrite the recording it reads; choose another -o")
    started = time.perf_counter()
    rec = read_recording(src)
    th_path, bands = recording_bands(rec, src, thresholds)
    sigma = rec.scenario.diagnoser.sigma
    result = ExportResult(dst, thresholds=th_path)
    rejects = RejectCounter()
    dst.parent.mkdir(parents=True, exist_ok=True)
    context = foxglove.Context()
    with foxglove.open_mcap(dst, allow_overwrite=True, context=context) as writer:
        _write_header(writer, src, rec.metadata.get(RUN_METADATA, {}))
        channels = FleetChannels(context, rec.scenario.ids, bands, sigma)
        for m in iter_messages(src):
            result.source[m.key] = result.source.get(m.key, 0) + 1
            env = receive(m.key, m.payload, rejects)
            if env is not None:
                channels.log(m.key, env.msg, m.log_time)
        channels.close()
    result.topics = dict(channels.counts)
    result.rejected = rejects.total
    result.seconds = time.perf_counter() - started
    return result


def _write_header(writer: foxglove.MCAPWriter, recording: Path, meta: dict[str, str]) -> None:
    """The run's metadata as the recording holds it (fleet, scenario name, seed, faults), and where it came from."""
    writer.write_metadata(EXPORT_METADATA, dict(meta) | {"source": str(recording)})
