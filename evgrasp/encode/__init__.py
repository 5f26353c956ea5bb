"""Event encoders (docs/encoding.md): frequency, SAE and LIF frames over time windows.

``EncoderConfig`` holds the parameters, ``StreamEncoder`` encodes a stream window by window
(state carried across pushes), ``encode_events`` a whole in-memory batch and ``encode_file``
a recording (or a directory of them) into an HDF5 frames file. (The name ``encode_file`` here
is the function; its module is reached as ``sys.modules["evgrasp.encode.encode_file"]`` or by
``from evgrasp.encode.encode_file import ...``.)
"""

from evgrasp.encode.config import CHANNELS, EncoderConfig, parse_channels
from evgrasp.encode.encode_file import EncodeSummary, encode_file
from evgrasp.encode.stream import StreamEncoder, encode_events

__all__ = ["CHANNELS", "EncodeSummary", "EncoderConfig", "StreamEncoder", "encode_events",
           "encode_file", "parse_channels"]
