"""Read PyTorch checkpoints (torch.save zip files) with the Python standard library only, and
write safetensors files. Nothing from the checkpoint is imported or executed: every class the
pickle names is replaced by a stand-in, tensors are read straight from the zip's storages.
Shared by convert_yolov5.py and convert_state_dict.py."""
import collections
import json
import os
import pickle
import struct
import sys
import zipfile

DTYPES = {  # storage class -> (safetensors dtype, bytes per element)
    "HalfStorage": ("F16", 2), "FloatStorage": ("F32", 4), "DoubleStorage": ("F64", 8),
    "BFloat16Storage": ("BF16", 2), "LongStorage": ("I64", 8), "IntStorage": ("I32", 4),
    "ShortStorage": ("I16", 2), "CharStorage": ("I8", 1), "ByteStorage": ("U8", 1),
    "BoolStorage": ("BOOL", 1),
}


class Stub:
    """Stands in for every class the pickle names (nn.Module subclasses, numpy types...)."""

    def __init__(self, *args, **kwargs):
        self._args = args

    def __setstate__(self, state):
        if isinstance(state, dict):
            self.__dict__.update(state)
        elif isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            self.__dict__.update(state[1] or {})
            if isinstance(state[0], dict):
                self.__dict__.update(state[0])
        else:
            self._state = state


class StorageType:
    def __init__(self, name):
        self.name = name


class TensorRef:
    def __init__(self, storage, offset, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, tuple(size), tuple(stride)


def rebuild_tensor(storage, offset, size, stride, *_rest):
    return TensorRef(storage, offset, size, stride)


def rebuild_parameter(data, *_rest):
    return data


class Unpickler(pickle.Unpickler):
    def __init__(self, f, storages):
        super().__init__(f)
        self.storages = storages

    def find_class(self, module, name):
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_tensor"):
            return rebuild_tensor
        if module == "torch._utils" and name in ("_rebuild_parameter", "_rebuild_parameter_with_state"):
            return rebuild_parameter
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch" and name.endswith("Storage"):
            return StorageType(name)
        if module in ("builtins", "__builtin__") and name in ("set", "frozenset", "slice", "complex"):
            return getattr(__import__("builtins"), name)
        return type(name, (Stub,), {"__module__": "stub." + module})

    def persistent_load(self, pid):
        # ('storage', storage_type, key, location, numel)
        kind, storage_type, key = pid[0], pid[1], str(pid[2])
        if kind != "storage" or not isinstance(storage_type, StorageType):
            raise ValueError(f"unsupported persistent id {pid!r}")
        self.storages[key] = storage_type.name
        return (storage_type.name, key)


def fail(msg):
    sys.exit(f"{os.path.basename(sys.argv[0])}: {msg}")


def load(path):
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        fail(f"{path}: not a zip-format torch checkpoint (torch >= 1.6 writes those)")
    pkl = [n for n in zf.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
    if not pkl:
        fail(f"{path}: no data.pkl inside")
    prefix = pkl[0][: -len("data.pkl")]
    storages = {}
    with zf.open(pkl[0]) as f:
        obj = Unpickler(f, storages).load()
    return zf, prefix, obj


def state_dict(module, prefix=""):
    """The state_dict of a pickled nn.Module, in registration order."""
    out = collections.OrderedDict()
    d = module.__dict__
    for name, t in (d.get("_parameters") or {}).items():
        if t is not None:
            out[prefix + name] = t
    non_persistent = d.get("_non_persistent_buffers_set") or set()
    for name, t in (d.get("_buffers") or {}).items():
        if t is not None and name not in non_persistent:
            out[prefix + name] = t
    for name, m in (d.get("_modules") or {}).items():
        if m is not None:
            out.update(state_dict(m, prefix + name + "."))
    return out


def tensor_bytes(zf, prefix, t):
    dtype_name, key = t.storage
    st, size = DTYPES[dtype_name]
    raw = zf.read(f"{prefix}data/{key}")
    numel = 1
    for s in t.size:
        numel *= s
    contiguous, expect = True, 1
    for dim, stride in zip(reversed(t.size), reversed(t.stride)):
        if dim != 1 and stride != expect:
            contiguous = False
        expect *= dim
    if contiguous:
        start = t.offset * size
        data = raw[start:start + numel * size]
    else:  # gather element by element (rare: state_dicts are contiguous)
        parts = []
        idx = [0] * len(t.size)
        for _ in range(numel):
            off = t.offset + sum(i * s for i, s in zip(idx, t.stride))
            parts.append(raw[off * size:(off + 1) * size])
            for k in reversed(range(len(idx))):
                idx[k] += 1
                if idx[k] < t.size[k]:
                    break
                idx[k] = 0
        data = b"".join(parts)
    if len(data) != numel * size:
        fail(f"storage {key} is shorter than its tensor: the checkpoint is truncated")
    return st, data


def half_to_float(data):
    return struct.pack(f"<{len(data) // 2}f", *struct.unpack(f"<{len(data) // 2}e", data))


def write_safetensors(dst, tensors, metadata):
    """tensors: [(name, dtype, shape, bytes)]. Written to DST.tmp, then renamed into place."""
    header, offset = {}, 0
    for name, st, shape, data in tensors:
        header[name] = {"dtype": st, "shape": shape, "data_offsets": [offset, offset + len(data)]}
        offset += len(data)
    header["__metadata__"] = metadata
    hbytes = json.dumps(header, separators=(",", ":")).encode()
    hbytes += b" " * (-len(hbytes) % 8)
    tmp = dst + ".tmp"
    os.makedirs(os.path.dirname(os.path.abspath(dst)), exist_ok=True)
    try:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(hbytes)))
            f.write(hbytes)
            for _, _, _, data in tensors:
                f.write(data)
        os.replace(tmp, dst)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def collect(zf, prefix, state, fp32=False):
    """[(name, dtype, shape, bytes)] of a name -> TensorRef mapping."""
    out = []
    for name, t in state.items():
        if not isinstance(t, TensorRef):
            continue
        st, data = tensor_bytes(zf, prefix, t)
        if fp32 and st == "F16":
            st, data = "F32", half_to_float(data)
        out.append((name, st, list(t.size), data))
    return out
