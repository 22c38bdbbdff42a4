"""The wire format: msgpack maps, numpy arrays as ``{"__nd__": True, "dtype", "shape", "data"}``.

Only plain numeric arrays travel (booleans, integers, floats); an array of objects would let a
message run code on the other side, so it is refused.
"""

import msgpack
import numpy as np

PROTOCOL = 1
KINDS = "biuf"  # numpy dtype kinds an array may have


class WireError(ValueError):
    """A message that is not this protocol's."""


def _default(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in KINDS:
            raise TypeError(f"arrays of dtype {obj.dtype} do not travel; use numbers")
        a = np.ascontiguousarray(obj)
        return {"__nd__": True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _hook(d):
    if d.get("__nd__") is not True:
        return d
    try:
        dtype = np.dtype(d["dtype"])
        shape = tuple(int(n) for n in d["shape"])
        if dtype.kind not in KINDS:
            raise WireError(f"an array of dtype {dtype} is refused; send numbers")
        return np.frombuffer(d["data"], dtype).reshape(shape).copy()
    except WireError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise WireError(f"a malformed array: {e}") from e


def pack(obj) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data) -> dict:
    """One message, a map; :class:`WireError` when it is anything else."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("send binary msgpack frames, not text")
    try:
        out = msgpack.unpackb(bytes(data), object_hook=_hook, raw=False)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several kinds on garbage
        raise WireError(f"not a msgpack message ({type(e).__name__}: {e})") from e
    if not isinstance(out, dict):
        raise WireError(f"a message is a map, got {type(out).__name__}")
    return out
