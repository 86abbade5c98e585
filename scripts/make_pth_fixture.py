#!/usr/bin/env python3
"""Convert a ResNet state-dict fixture from safetensors to a PyTorch `.pth` file, no PyTorch needed.

    tests/fixtures/resnet_<name>_state.safetensors  ->  tests/fixtures/resnet_<name>_state.pth

The output uses the zip format that `torch.save(state_dict, f)` has written since
PyTorch 1.6 (`_use_new_zipfile_serialization=True`). The tensors keep the values, dtypes
and shapes of the safetensors file.

File layout
-----------
A zip archive. Every entry is STORED (not compressed), and every entry sits under one
root directory, `archive/`. That is the name `torch.save` uses when it writes to a file
object; when it is given a path it uses the file's stem instead. Readers, `torch.load`
and burn-store's `PytorchStore` included, take the directory holding `data.pkl` as the
root. The entries, in the order `torch.save` writes them:

  archive/data.pkl       the pickled object (pickle protocol 2, torch's default)
  archive/byteorder      "little"
  archive/data/<key>     raw little-endian bytes of one storage, C order; key = "0", "1", ...
  archive/version        "3\\n", the serialization format version (not the torch release)

As in `torch.save`, the data of each entry starts at a 64-byte boundary in the file. The
local header gets an extra field, ID 0x4246 ("FB"), as padding. Torch puts that field in
the local header only, and so does this script; the central directory has no extra
fields. `torch.load` does not need the alignment and burn-store does not either; it only
makes the file match torch's layout.

The pickle
----------
`torch.save` pickles with the standard `pickle.Pickler`. It only overrides
`persistent_id`, so that storages are kept out of the pickle. This script does the same
thing, with stand-ins for the torch objects. For a state dict the pickle is:

  collections.OrderedDict(), then SETITEMS with one (key, tensor) pair per entry,
  then BUILD with {"_metadata": OrderedDict(module prefix -> {"version": v})}
  (that is `state_dict()._metadata`; BatchNorm has version 2, every other module 1)

and each tensor is the REDUCE call

  torch._utils._rebuild_tensor_v2(storage, storage_offset=0, size, stride,
                                  requires_grad=False, backward_hooks=OrderedDict())

with `size` and `stride` as plain tuples of ints (a 0-d tensor such as
`num_batches_tracked` has size () and stride ()). The storage is not pickled
inline. It becomes a persistent id (BINPERSID), the tuple

  ("storage", torch.FloatStorage | torch.LongStorage, "<key>", "cpu", numel)

where numel counts elements, not bytes. Its bytes are archive/data/<key>.

The globals in the pickle are exactly `collections.OrderedDict`, `torch._utils
._rebuild_tensor_v2`, `torch.FloatStorage` and `torch.LongStorage`. Each one is written
as a GLOBAL opcode, "module\\nname\\n". The pickler looks each object up again by that
name, so while it runs, stand-in `torch` and `torch._utils` modules are placed in
`sys.modules`. The real entries are restored afterwards.

Keys are written in torchvision's `state_dict()` order (module registration order),
not in the sorted order the safetensors file uses.

Determinism
-----------
The entry timestamps are fixed at 1980-01-01 00:00:00, and the permissions and the
creating system are fixed too. The pickle has no hash-ordered containers. Rerunning the
script gives byte-identical output.

Verification
------------
After writing, the script opens the file again with an independent loader: a restricted
`pickle.Unpickler` that allows only the four globals above, plus `persistent_load`
reading from the zip. It checks that every tensor matches the safetensors file exactly
(dtype, shape and bytes) and that the archive's CRCs are good. It also runs
`pickletools` over data.pkl and checks that only the opcodes and globals listed above
appear.

Usage (from the repository root):

    python3 -m pip install numpy safetensors && python3 scripts/make_pth_fixture.py [name ...]

`name` defaults to `basic`; `bottleneck` also works.
"""

import collections
import contextlib
import io
import json
import os
import pickle
import pickletools
import struct
import sys
import types
import zipfile

import numpy as np
from safetensors import safe_open

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = os.path.join(ROOT, "tests", "fixtures")

ARCHIVE = "archive"
PICKLE_PROTOCOL = 2  # torch.serialization.DEFAULT_PROTOCOL
ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)
ALIGNMENT = 64  # torch's PyTorchStreamWriter aligns record data to 64 bytes
PADDING_EXTRA_ID = 0x4246  # b"FB" little-endian, the ID torch uses for its padding field

# numpy dtype -> name of the typed-storage class torch writes in the persistent id.
STORAGE_TYPES = {
    np.dtype("float32"): "FloatStorage",
    np.dtype("int64"): "LongStorage",
}

EXPECTED_GLOBALS = {
    ("collections", "OrderedDict"),
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch", "FloatStorage"),
    ("torch", "LongStorage"),
}

# Every opcode a protocol-2 pickle of this object can contain. The burn-store /
# pytorch-reader 0.22.1 parser implements all of them.
ALLOWED_OPCODES = {
    "PROTO", "STOP", "GLOBAL", "EMPTY_TUPLE", "EMPTY_DICT", "REDUCE", "BUILD", "MARK",
    "SETITEMS", "SETITEM", "BINPUT", "LONG_BINPUT", "BINGET", "LONG_BINGET", "BINUNICODE",
    "BININT1", "BININT2", "BININT", "LONG1", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3",
    "NEWFALSE", "NEWTRUE", "BINPERSID",
}


# --------------------------------------------------------------------------
# Stand-ins for the torch objects that appear in the pickle
# --------------------------------------------------------------------------

def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks,
                       metadata=None):
    """Stand-in for torch._utils._rebuild_tensor_v2. Pickling only records its name."""
    raise RuntimeError("stand-in for torch._utils._rebuild_tensor_v2; not callable")


_rebuild_tensor_v2.__module__ = "torch._utils"
_rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"


def _storage_class(name):
    """A class that pickles as the global `torch.<name>`."""
    return type(name, (), {"__module__": "torch", "__qualname__": name})


STORAGE_CLASSES = {name: _storage_class(name) for name in sorted(set(STORAGE_TYPES.values()))}


class FakeStorage:
    """A typed storage: the bytes of archive/data/<key>, written as a persistent id."""

    def __init__(self, key, array):
        self.key = key
        self.storage_class = STORAGE_CLASSES[STORAGE_TYPES[array.dtype]]
        self.numel = int(array.size)
        self.data = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<")).tobytes()


class FakeTensor:
    """A contiguous CPU tensor that reduces the way torch.Tensor.__reduce_ex__ does."""

    def __init__(self, storage, shape):
        self.storage = storage
        self.shape = tuple(int(d) for d in shape)

    def stride(self):
        strides, step = [], 1
        for dim in reversed(self.shape):
            strides.append(step)
            step *= dim
        return tuple(reversed(strides))

    def __reduce_ex__(self, protocol):
        backward_hooks = collections.OrderedDict()
        return (_rebuild_tensor_v2,
                (self.storage, 0, self.shape, self.stride(), False, backward_hooks))


class StorageIdPickler(pickle.Pickler):
    """pickle.Pickler that writes storages as persistent ids, as torch.save does."""

    def persistent_id(self, obj):
        if isinstance(obj, FakeStorage):
            return ("storage", obj.storage_class, obj.key, "cpu", obj.numel)
        return None


@contextlib.contextmanager
def fake_torch_modules():
    """Put stand-in `torch` / `torch._utils` modules in sys.modules while pickling.

    The pickler checks each global by importing `module` and looking up `name`, so the
    stand-ins have to be findable there. Whatever was in sys.modules before is restored.
    """
    torch_mod = types.ModuleType("torch")
    utils_mod = types.ModuleType("torch._utils")
    utils_mod._rebuild_tensor_v2 = _rebuild_tensor_v2
    torch_mod._utils = utils_mod
    for name, cls in STORAGE_CLASSES.items():
        setattr(torch_mod, name, cls)
    saved = {name: sys.modules.get(name) for name in ("torch", "torch._utils")}
    sys.modules["torch"] = torch_mod
    sys.modules["torch._utils"] = utils_mod
    try:
        yield
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


# --------------------------------------------------------------------------
# torchvision ResNet state-dict order and _metadata
# --------------------------------------------------------------------------

# Children of each torchvision module, in registration (= state_dict) order.
RESNET_CHILDREN = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4",
                   "avgpool", "fc"]
BASIC_CHILDREN = ["conv1", "bn1", "relu", "conv2", "bn2", "downsample"]
BOTTLENECK_CHILDREN = ["conv1", "bn1", "conv2", "bn2", "conv3", "bn3", "relu", "downsample"]
# Parameters, then buffers, as registered by each leaf module.
LEAF_TENSORS = {
    "conv": ["weight", "bias"],
    "bn": ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"],
    "linear": ["weight", "bias"],
}


def resnet_modules(keys, block):
    """(prefix, kind) for every module of a torchvision ResNet, in state_dict order.

    kind is "conv", "bn", "linear" or "other". The blocks per layer and whether a block
    has a downsample branch are read off `keys`.
    """
    block_children = BASIC_CHILDREN if block == "basic" else BOTTLENECK_CHILDREN
    out = [("", "other")]
    for child in RESNET_CHILDREN:
        if child.startswith("layer"):
            out.append((child, "other"))
            n_blocks = 1 + max(int(k.split(".")[1]) for k in keys if k.startswith(child + "."))
            for b in range(n_blocks):
                bp = f"{child}.{b}"
                out.append((bp, "other"))
                for sub in block_children:
                    p = f"{bp}.{sub}"
                    if sub == "downsample":
                        if any(k.startswith(p + ".") for k in keys):
                            out += [(p, "other"), (p + ".0", "conv"), (p + ".1", "bn")]
                    elif sub == "relu":
                        out.append((p, "other"))
                    else:
                        out.append((p, "conv" if sub.startswith("conv") else "bn"))
        elif child in ("relu", "maxpool", "avgpool"):
            out.append((child, "other"))
        else:
            out.append((child, {"conv1": "conv", "bn1": "bn", "fc": "linear"}[child]))
    return out


def state_dict_order(keys, modules):
    """Sort `keys` the way torchvision's state_dict() lists them. Every key must be known."""
    ordered = []
    for prefix, kind in modules:
        for name in LEAF_TENSORS.get(kind, []):
            key = f"{prefix}.{name}"
            if key in keys:
                ordered.append(key)
    missing = set(keys) - set(ordered)
    if missing:
        raise ValueError(f"keys outside the torchvision ResNet layout: {sorted(missing)}")
    return ordered


def state_dict_metadata(modules):
    """state_dict()._metadata: every module prefix -> {"version": module._version}."""
    return collections.OrderedDict(
        (prefix, {"version": 2 if kind == "bn" else 1}) for prefix, kind in modules
    )


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------

def zip_info(name):
    info = zipfile.ZipInfo(name, date_time=ZIP_DATE_TIME)
    info.compress_type = zipfile.ZIP_STORED
    info.create_system = 3  # Unix
    info.external_attr = 0o100644 << 16  # regular file, rw-r--r--
    return info


def write_entry(zf, name, data):
    """Add a STORED entry whose data starts on an ALIGNMENT-byte boundary in the file."""
    info = zip_info(name)
    header_offset = zf.fp.tell()
    # Local file header: 30 fixed bytes, then the name, then the extra field.
    unpadded = header_offset + 30 + len(name.encode("ascii")) + 4
    pad = (-unpadded) % ALIGNMENT
    info.extra = struct.pack("<HH", PADDING_EXTRA_ID, pad) + b"Z" * pad
    zf.writestr(info, data)
    data_start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    assert data_start % ALIGNMENT == 0, (name, data_start)
    # The local header has been written by now. As in torch's files, the padding stays
    # there only: clearing it here keeps it out of the central directory.
    info.extra = b""


def build_pickle(tensors, metadata):
    """Pickle the state dict; returns (data.pkl bytes, storages in key order)."""
    state = collections.OrderedDict()
    storages = []
    for name, array in tensors.items():
        storage = FakeStorage(str(len(storages)), array)
        storages.append(storage)
        state[name] = FakeTensor(storage, array.shape)
    state._metadata = metadata
    buf = io.BytesIO()
    with fake_torch_modules():
        StorageIdPickler(buf, protocol=PICKLE_PROTOCOL).dump(state)
    return buf.getvalue(), storages


def write_pth(path, tensors, metadata):
    pkl, storages = build_pickle(tensors, metadata)
    tmp = path + ".tmp"
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=False) as zf:
        write_entry(zf, f"{ARCHIVE}/data.pkl", pkl)
        write_entry(zf, f"{ARCHIVE}/byteorder", b"little")
        for storage in storages:
            write_entry(zf, f"{ARCHIVE}/data/{storage.key}", storage.data)
        write_entry(zf, f"{ARCHIVE}/version", b"3\n")
    os.replace(tmp, path)


# --------------------------------------------------------------------------
# Verification (an independent loader; shares no code with the writer above)
# --------------------------------------------------------------------------

class _StorageMarker:
    def __init__(self, dtype):
        self.dtype = dtype


class CheckingUnpickler(pickle.Unpickler):
    """Restricted unpickler that rebuilds tensors as numpy arrays from the zip's storages."""

    STORAGE_DTYPES = {"FloatStorage": np.dtype("<f4"), "LongStorage": np.dtype("<i8")}

    def __init__(self, fileobj, zf, root):
        super().__init__(fileobj)
        self.zf = zf
        self.root = root
        self.seen_keys = []

    def find_class(self, module, name):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return self.rebuild_tensor_v2
        if module == "torch" and name in self.STORAGE_DTYPES:
            return _StorageMarker(self.STORAGE_DTYPES[name])
        raise pickle.UnpicklingError(f"unexpected global {module}.{name}")

    def persistent_load(self, pid):
        tag, storage_type, key, location, numel = pid
        assert tag == "storage" and location == "cpu", pid
        assert isinstance(storage_type, _StorageMarker), pid
        assert isinstance(key, str) and isinstance(numel, int), pid
        raw = self.zf.read(f"{self.root}data/{key}")
        assert len(raw) == numel * storage_type.dtype.itemsize, (key, len(raw), numel)
        self.seen_keys.append(key)
        return np.frombuffer(raw, dtype=storage_type.dtype)

    @staticmethod
    def rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks):
        assert type(size) is tuple and type(stride) is tuple and len(size) == len(stride)
        assert all(type(v) is int and v >= 0 for v in size + stride)
        assert requires_grad is False
        assert isinstance(backward_hooks, collections.OrderedDict) and not backward_hooks
        itemsize = storage.dtype.itemsize
        return np.lib.stride_tricks.as_strided(
            storage[storage_offset:], shape=size,
            strides=tuple(s * itemsize for s in stride)).copy()


def verify(path, reference, expected_order):
    with zipfile.ZipFile(path) as zf:
        assert zf.testzip() is None, "bad CRC"
        names = zf.namelist()
        roots = [n[: -len("data.pkl")] for n in names if n.endswith("data.pkl")]
        assert roots == [f"{ARCHIVE}/"], roots
        root = roots[0]
        for info in zf.infolist():
            assert info.compress_type == zipfile.ZIP_STORED, info.filename
            assert info.date_time == ZIP_DATE_TIME, info.filename
            assert info.filename.startswith(root), info.filename
        with open(path, "rb") as raw:
            blob = raw.read()
        for info in zf.infolist():
            # Local file header: signature, 5 x u16, 3 x u32, name length, extra length.
            fields = struct.unpack_from("<4s5H3I2H", blob, info.header_offset)
            assert fields[0] == b"PK\x03\x04", info.filename
            data_start = info.header_offset + 30 + fields[-2] + fields[-1]
            assert data_start % ALIGNMENT == 0, (info.filename, data_start)
            assert blob[data_start:data_start + info.file_size] == zf.read(info.filename)
        assert zf.read(root + "byteorder") == b"little"
        assert zf.read(root + "version") == b"3\n"
        pkl = zf.read(root + "data.pkl")

        # Opcode and global audit.
        assert pkl[:2] == b"\x80\x02", "not a protocol-2 pickle"
        ops, globals_seen = set(), set()
        for op, arg, _pos in pickletools.genops(pkl):
            ops.add(op.name)
            if op.name == "GLOBAL":
                module, name = arg.split(" ", 1)
                globals_seen.add((module, name))
        assert ops <= ALLOWED_OPCODES, sorted(ops - ALLOWED_OPCODES)
        assert globals_seen == EXPECTED_GLOBALS, globals_seen

        up = CheckingUnpickler(io.BytesIO(pkl), zf, root)
        state = up.load()
        data_keys = sorted(n[len(root + "data/"):] for n in names if n.startswith(root + "data/"))
        assert sorted(up.seen_keys) == data_keys, "storages and data/ entries differ"
        assert len(set(up.seen_keys)) == len(up.seen_keys), "a storage is shared"

    assert type(state) is collections.OrderedDict
    assert list(state) == expected_order, "key order"
    assert set(state) == set(reference)
    for key, ref in reference.items():
        got = state[key]
        assert got.dtype == ref.dtype.newbyteorder("<"), (key, got.dtype, ref.dtype)
        assert got.shape == ref.shape, (key, got.shape, ref.shape)
        assert got.tobytes() == np.ascontiguousarray(ref).tobytes(), key
    meta = state._metadata
    assert type(meta) is collections.OrderedDict and meta[""] == {"version": 1}
    return len(state), len(pkl), ops


def load_safetensors(path):
    with safe_open(path, "np") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, (f.metadata() or {})


def main(argv):
    names = argv or ["basic"]
    for name in names:
        src = os.path.join(FIXTURES, f"resnet_{name}_state.safetensors")
        dst = os.path.join(FIXTURES, f"resnet_{name}_state.pth")
        reference, st_meta = load_safetensors(src)
        for key, arr in reference.items():
            if arr.dtype not in STORAGE_TYPES:
                raise ValueError(f"{key}: unsupported dtype {arr.dtype}")
        block = json.loads(st_meta["config"])["block"]
        modules = resnet_modules(list(reference), block)
        order = state_dict_order(list(reference), modules)
        tensors = collections.OrderedDict((k, reference[k]) for k in order)
        write_pth(dst, tensors, state_dict_metadata(modules))
        n, pkl_len, ops = verify(dst, reference, order)
        print(f"wrote {os.path.relpath(dst, ROOT)} ({os.path.getsize(dst)} bytes): "
              f"{n} tensors, data.pkl {pkl_len} bytes; round trip exact; "
              f"opcodes {' '.join(sorted(ops))}")


if __name__ == "__main__":
    main(sys.argv[1:])
