"""Frame sources: every camera backend behind one ``async recv() -> Frame`` seam.

The backend is chosen here and only here, from the URI scheme in the scene's pair config
(``v4l2://``, ``dv1394://``, ``iidc://``, ``file://``, ``synthetic://``), so the rest of the
client never branches on hardware. Backend modules are imported lazily: a machine without
FireWire libraries can still run file and V4L2 sources. A stereo pair is two sources.
"""

from __future__ import annotations

import importlib

from capture_client.sources.base import (
    Frame,
    FrameSource,
    MonotonicRebaser,
    Pacer,
    SourceConfig,
    SourceStats,
    SourceUri,
    ThreadedFrameSource,
)
from common.errors import ConfigError

#: URI scheme -> (module, class); each class has ``from_uri(SourceUri, SourceConfig)``
BACKENDS: dict[str, tuple[str, str]] = {
    "v4l2": ("capture_client.sources.v4l2", "V4l2Source"),
    "dv1394": ("capture_client.sources.dv1394", "DvFirewireSource"),
    "iidc": ("capture_client.sources.iidc", "IidcSource"),
    "file": ("capture_client.sources.file", "FileSource"),
    "synthetic": ("capture_client.sources.synthetic", "SyntheticSource"),
}


def open_source(uri: str, config: SourceConfig | None = None) -> FrameSource:
    """The source for ``uri`` (not started yet: ``await source.start()`` or just ``recv()``).

    Raises ConfigError for an unknown scheme or parameter; device errors (missing camera,
    permissions, missing tools) surface from ``start()``.
    """
    parsed = SourceUri.parse(uri)
    if parsed.scheme not in BACKENDS:
        raise ConfigError(f"unknown source scheme '{parsed.scheme}' in '{uri}'", key="source",
                          hint="one of " + ", ".join(f"{s}://" for s in BACKENDS))
    module_name, class_name = BACKENDS[parsed.scheme]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            raise ConfigError(f"source backend '{parsed.scheme}://' is not built yet",
                              key="source") from exc
        raise
    cls = getattr(module, class_name)
    return cls.from_uri(parsed, config or SourceConfig())  # type: ignore[no-any-return]


__all__ = ["BACKENDS", "Frame", "FrameSource", "MonotonicRebaser", "Pacer", "SourceConfig",
           "SourceStats", "SourceUri", "ThreadedFrameSource", "open_source"]
