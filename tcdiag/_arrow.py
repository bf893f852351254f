"""Arrow arrays from numpy without ``pa.array``: pyarrow's ``pa.array`` checks every input for a
pandas object and so imports pandas (0.25-0.3 s of a `tcdiag decode` process that never needs it).
These build the same arrays from buffers."""

from __future__ import annotations

import numpy as np
import pyarrow as pa


def num(x, mask=None) -> pa.Array:
    """A numeric (or bool) numpy array as an Arrow array; ``mask`` True = null."""
    x = np.asarray(x)
    if x.dtype == bool:
        x = x.astype(np.uint8)
        t = pa.bool_()
        data = pa.py_buffer(np.packbits(x, bitorder="little"))
    else:
        x = np.ascontiguousarray(x)
        t = pa.from_numpy_dtype(x.dtype)
        data = pa.py_buffer(x)
    valid, nulls = None, 0
    if mask is not None:
        mask = np.asarray(mask, bool)
        nulls = int(mask.sum())
        if nulls:
            valid = pa.py_buffer(np.packbits(~mask, bitorder="little"))
    return pa.Array.from_buffers(t, len(x), [valid, data], null_count=nulls)


def strs(items) -> pa.Array:
    """A list of str as an Arrow string array."""
    enc = [str(s).encode() for s in items]
    offs = np.zeros(len(enc) + 1, np.int32)
    if enc:
        offs[1:] = np.cumsum([len(e) for e in enc])
    return pa.Array.from_buffers(pa.string(), len(enc), [None, pa.py_buffer(offs), pa.py_buffer(b"".join(enc))])


def chunked_dictionary(chunks, dictionary: pa.Array, index_type=pa.int16()) -> pa.ChunkedArray:
    """A chunked dictionary column over one shared ``dictionary`` (the Parquet writer then keeps
    one dictionary per column chunk instead of falling back to plain values). ``chunks``: pairs
    (codes, null_mask) — codes any integer array in range, mask None/False for no nulls — or
    (length, None) for a chunk of nulls. Built from buffers: the codes are ours and in range, so
    no validation pass."""
    t = pa.dictionary(index_type, dictionary.type)
    npt = np.dtype(index_type.to_pandas_dtype())
    out = []
    for codes, mask in chunks:
        if np.isscalar(codes):
            k = int(codes)
            out.append(pa.DictionaryArray.from_buffers(t, k, [pa.py_buffer(np.zeros((k + 7) // 8, np.uint8)),
                                                              pa.py_buffer(np.zeros(k, npt))], dictionary, null_count=k))
            continue
        codes = np.ascontiguousarray(codes, dtype=npt)
        valid, nulls = None, 0
        if mask is not None and mask is not False:
            mask = np.asarray(mask, bool)
            nulls = int(mask.sum())
            if nulls:
                codes = np.where(mask, 0, codes).astype(npt, copy=False)
                valid = pa.py_buffer(np.packbits(~mask, bitorder="little"))
        out.append(pa.DictionaryArray.from_buffers(t, codes.size, [valid, pa.py_buffer(codes)], dictionary, null_count=nulls))
    return pa.chunked_array(out, type=t)
