"""The wire format: msgpack maps, numpy arrays as ``{"__nd__": True, "dtype", "shape", "data"}``.

Only plain numeric arrays travel (booleans, integers, floats); an array of objects would let a
message run code on the other side, so it is refused.

A client on the server's own machine may leave its large arrays (a camera frame) in a POSIX
shared-memory segment of its own and send ``{"__shm__": True, "name", "offset", "dtype",
"shape"}`` instead (:class:`SharedArrays`, :func:`read_shared`): copying a frame through a socket
costs more than the rest of the trip.
"""

from __future__ import annotations

import os
import re
import secrets
import weakref

import msgpack
import numpy as np

PROTOCOL = 1
KINDS = "biuf"  # numpy dtype kinds an array may have
SHARED_MIN_BYTES = 1 << 12  # smaller arrays (K, a pose) travel in the message
SHARED_NAME = re.compile(r"aoc_[0-9a-f]{16}")  # the only segments a server reads: a client's, never a path
SHARED_DIR = "/dev/shm"  # where Linux keeps POSIX shared memory


class WireError(ValueError):
    """A message that is not this protocol's."""


def _default(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in KINDS:
            raise TypeError(f"arrays of dtype {obj.dtype} do not travel; use numbers")
        a = obj if obj.flags.c_contiguous else np.ascontiguousarray(obj)  # which makes a 0-d array 1-d
        data = memoryview(a).cast("B") if a.size else b""  # packed from the array's own memory, not a copy
        return {"__nd__": True, "dtype": a.dtype.str, "shape": list(obj.shape), "data": data}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _hook(d):
    if d.get("__nd__") is not True:
        return d
    try:
        dtype, shape = _array_spec(d)
        return np.frombuffer(d["data"], dtype).reshape(shape).copy()
    except WireError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise WireError(f"a malformed array: {e}") from e


def pack(obj) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


FRAGMENT = 1 << 16  # the websocket frames a large message goes in: small enough for memory malloc reuses


class Packer:
    """A sender's messages packed into one buffer of its own, reused for every message, and given
    as views of :data:`FRAGMENT` bytes, each sent as a websocket frame. A frame's bytes then go out
    without a fresh megabyte of memory per message, and fresh memory costs a page fault per 4 kB
    (malloc maps big buffers anew each time; the websocket masks each fragment into a copy of its size)."""

    def __init__(self):
        self._packer = None

    def chunks(self, obj) -> list[memoryview]:
        """``obj`` packed, as views valid until the next call (drop them once sent)."""
        try:
            self._packer.reset()
        except (AttributeError, BufferError):  # the first message, or views of the last one still held
            self._packer = msgpack.Packer(default=_default, use_bin_type=True, autoreset=False)
        self._packer.pack(obj)
        view = self._packer.getbuffer()
        return [view[k : k + FRAGMENT] for k in range(0, len(view), FRAGMENT)]


def unpack(data, shared=None) -> dict:
    """One message, a map; :class:`WireError` when it is anything else. ``shared(ref)``: how to
    read an array left in shared memory (e.g. :func:`read_shared`); None refuses them."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("send binary msgpack frames, not text")

    def hook(d):
        if d.get("__shm__") is not True:
            return _hook(d)
        if shared is None:
            raise WireError("shared memory: taken only from a client on the server's own machine")
        return shared(d)

    try:
        out = msgpack.unpackb(bytes(data), object_hook=hook, raw=False)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several kinds on garbage
        raise WireError(f"not a msgpack message ({type(e).__name__}: {e})") from e
    if not isinstance(out, dict):
        raise WireError(f"a message is a map, got {type(out).__name__}")
    return out


def _array_spec(d):
    dtype = np.dtype(d["dtype"])
    shape = tuple(int(n) for n in d["shape"])
    if dtype.kind not in KINDS:
        raise WireError(f"an array of dtype {dtype} is refused; send numbers")
    if any(n < 0 for n in shape):
        raise WireError(f"a malformed array: shape {shape}")
    return dtype, shape


def read_shared(ref: dict, max_bytes: int) -> np.ndarray:
    """A copy of the array a client left in its shared-memory segment (``ref``: the message's map)."""
    try:
        dtype, shape = _array_spec(ref)
        name, offset = str(ref["name"]), int(ref["offset"])
    except WireError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise WireError(f"shared memory: a malformed reference: {e}") from e
    if not SHARED_NAME.fullmatch(name):
        raise WireError(f"shared memory: {name!r} is not a client's segment (aoc_ and 16 hex digits)")
    count = int(np.prod(shape, dtype=np.int64))
    if offset < 0:
        raise WireError(f"shared memory: offset {offset} is negative")
    if count * dtype.itemsize > max_bytes:
        raise WireError(f"shared memory: an array of {count * dtype.itemsize} bytes is more than the server takes")
    try:
        a = np.fromfile(os.path.join(SHARED_DIR, name), dtype, count, offset=offset)
    except OSError as e:
        raise WireError(f"shared memory: no segment {name} on the server's machine ({e.strerror})") from e
    if a.size != count:
        raise WireError(f"shared memory: segment {name} holds fewer bytes than a {shape} array at offset {offset}")
    return a.reshape(shape)


class SharedArrays:
    """The sender's side: one shared-memory segment, reused for every message and grown when an
    array does not fit (a new segment under a new name). Removed by :meth:`close`, when the client
    is collected or the program ends without it, and by Python's resource tracker if the process
    dies first."""

    def __init__(self):
        self.segment = None
        self._remove = None  # the segment's finalizer: runs once, at close(), collection or exit

    def put(self, fields: dict) -> dict:
        """``fields`` with each array of :data:`SHARED_MIN_BYTES` or more written to the segment and
        replaced by its reference."""
        big = [k for k, v in fields.items() if isinstance(v, np.ndarray) and v.nbytes >= SHARED_MIN_BYTES]
        offsets, total = {}, 0
        for k in big:
            offsets[k] = total
            total += -(-fields[k].nbytes // 64) * 64  # each array starts on a 64-byte line
        if not big:
            return fields
        if self.segment is None or self.segment.size < total:
            self.close()
            from multiprocessing import shared_memory

            name = "aoc_" + secrets.token_hex(8)
            self.segment = shared_memory.SharedMemory(name=name, create=True, size=total)
            self._remove = weakref.finalize(self, _remove_segment, self.segment)
        out = dict(fields)
        for k in big:
            a = np.ascontiguousarray(fields[k])
            np.ndarray(a.shape, a.dtype, self.segment.buf, offsets[k])[...] = a
            out[k] = {"__shm__": True, "name": self.segment.name, "offset": offsets[k], "dtype": a.dtype.str}
            out[k]["shape"] = list(a.shape)
        return out

    def close(self) -> None:
        if self._remove is not None:
            self._remove()
        self.segment = self._remove = None


def _remove_segment(segment) -> None:
    """Unmap and remove one segment (a server that read it keeps its own copy of what it needs)."""
    try:
        segment.close()
    except BufferError:  # a view of its buffer is still alive: the mapping goes with the process
        pass
    try:
        segment.unlink()
    except FileNotFoundError:
        pass
