"""The decoding step's 4-bit matrix-vector products in C (``q4_kernel.c``), built on the machine that
runs it and called through ctypes.

Why not torch's own int4 kernel: on x86 it is vectorized in bf16 only, so every input is rounded to
8 significant bits and the outputs again, which moves SmolLM2's logits by a few hundredths (enough to
swap a near tie; ``model.lm.packed`` decides those again on the fp32 weights). This kernel rounds each
input once to 15 bits of its group's largest value and keeps the rest in float32, holds Q4_1's
float16 scales and minimums as the file does, and runs a token through the whole decoder in one call
(``q4_decode_step``: norms, matrices, rotary, attention on the answer's KV buffers, gated MLP), where
the torch step spends a dispatch on each of a few hundred small operations.

The shared library is compiled once per source, compiler and CPU (``-O3 -march=native``) into
``<cache>/kernels/`` and loaded from there on later starts; a machine without a C compiler (or where
it fails) keeps torch's kernel, and :func:`load_q4_kernel` says why.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("q4_kernel.c")
FLAGS = ("-O3", "-march=native", "-shared", "-fPIC", "-std=gnu11")
GROUP_SIZE = 32  # weights per float16 scale and minimum (Q4_1's block); the source's GROUP


class KernelUnavailable(RuntimeError):
    """The kernel could not be built or loaded here; the message says why."""


class _Matrix(ctypes.Structure):
    _fields_ = [
        ("q", ctypes.c_void_p),
        ("d", ctypes.c_void_p),
        ("m", ctypes.c_void_p),
        ("bias", ctypes.c_void_p),
        ("N", ctypes.c_int64),
        ("K", ctypes.c_int64),
        ("Gp", ctypes.c_int64),
    ]


class Q4Layer(ctypes.Structure):
    """One decoder layer for ``q4_decode_step``; keys, values and capacity are set each step."""

    _fields_ = [
        ("qkv", _Matrix),
        ("o", _Matrix),
        ("gate_up", _Matrix),
        ("down", _Matrix),
        ("input_norm", ctypes.c_void_p),
        ("post_norm", ctypes.c_void_p),
        ("eps", ctypes.c_float),
        ("keys", ctypes.c_void_p),
        ("values", ctypes.c_void_p),
        ("capacity", ctypes.c_int64),
    ]


class Q4Shape(ctypes.Structure):
    _fields_ = [
        ("hidden", ctypes.c_int64),
        ("heads", ctypes.c_int64),
        ("kv_heads", ctypes.c_int64),
        ("head_dim", ctypes.c_int64),
        ("intermediate", ctypes.c_int64),
        ("scaling", ctypes.c_float),
    ]


@dataclass(frozen=True, eq=False)  # holds a library handle: compare by identity
class Q4Kernel:
    """The loaded library. ``vectorized``: built with its AVX-512 VNNI path (else the portable loop)."""

    library: ctypes.CDLL
    path: Path
    vectorized: bool

    @property
    def description(self) -> str:
        return f"q4_kernel.c ({'AVX-512 VNNI' if self.vectorized else 'portable C'})"


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def _flags(portable: bool) -> tuple[str, ...]:
    return (*FLAGS, "-DQ4_PORTABLE") if portable else FLAGS


def _library_path(cache_dir: Path, compiler: str, flags: tuple[str, ...]) -> Path:
    """One file per source, compiler, flags and CPU: ``-march=native`` code runs only where it was built."""
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=False).stdout
    cpu = ""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():  # the first processor's model and flags: what -march=native reads
        cpu = cpuinfo.read_text(errors="replace").split("\n\n")[0]
    key = hashlib.sha256(
        "\0".join([SOURCE.read_text(), compiler, version, " ".join(flags), platform.machine(), cpu]).encode()
    ).hexdigest()[:16]
    return cache_dir / f"q4_kernel-{key}.so"


def _build(path: Path, compiler: str, flags: tuple[str, ...]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # Built beside its final name and renamed: a second process building at once never loads half a file.
    fd, tmp = tempfile.mkstemp(prefix=".q4_kernel-", suffix=".so", dir=path.parent)
    os.close(fd)
    try:
        done = subprocess.run(
            [compiler, *flags, "-o", tmp, str(SOURCE), "-lm"], capture_output=True, text=True, check=False
        )
        if done.returncode != 0:
            raise KernelUnavailable(f"{compiler} failed on {SOURCE.name}: {done.stderr.strip()[-400:]}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_q4_kernel(cache_dir: Path, portable: bool = False) -> Q4Kernel:
    """Build (once) and load the kernel; raises :class:`KernelUnavailable` saying why not. ``portable``:
    without the AVX-512 path (the tests check the two agree)."""
    compiler = _compiler()
    if compiler is None:
        raise KernelUnavailable("no C compiler (cc, gcc or clang) on PATH")
    flags = _flags(portable)
    path = _library_path(cache_dir, compiler, flags)
    if not path.is_file():
        try:
            _build(path, compiler, flags)
        except OSError as e:
            raise KernelUnavailable(f"cannot build into {path.parent}: {e}") from e
    try:
        library = ctypes.CDLL(str(path))
    except OSError as e:
        raise KernelUnavailable(f"cannot load {path}: {e}") from e
    library.q4_gemv.restype = ctypes.c_int
    library.q4_gemv.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p]
    library.q4_gemv.argtypes += [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p]
    library.q4_step_scratch.restype = ctypes.c_int64
    library.q4_step_scratch.argtypes = [ctypes.POINTER(Q4Shape), ctypes.c_int64, ctypes.c_int64]
    library.q4_decode_step.restype = ctypes.c_int
    library.q4_decode_step.argtypes = [
        ctypes.c_void_p, ctypes.c_int64, ctypes.POINTER(Q4Shape), ctypes.POINTER(Q4Layer), ctypes.c_int64,
        ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p,
        ctypes.c_void_p,
    ]  # fmt: skip
    if library.q4_group_size() != GROUP_SIZE:
        raise KernelUnavailable(f"{path.name}: group size {library.q4_group_size()}, expected {GROUP_SIZE}")
    return Q4Kernel(library=library, path=path, vectorized=bool(library.q4_vectorized()))


class Q4Matrix:
    """One (N, K) weight in the kernel's layout, from Q4_1 groups (``q`` (N, K) in [0, 15], ``scale`` and
    ``minimum`` (N, K // 32)), with its bias (N,) or None. Holds the tensors the C struct points at."""

    def __init__(
        self,
        kernel: Q4Kernel,
        q: torch.Tensor,
        scale: torch.Tensor,
        minimum: torch.Tensor,
        bias: torch.Tensor | None = None,
    ) -> None:
        N, K = q.shape
        most = int(kernel.library.q4_max_k())
        if K % GROUP_SIZE or most < K:
            raise ValueError(f"K = {K}: the kernel takes whole groups of {GROUP_SIZE} up to {most}")
        G = K // GROUP_SIZE
        Gp = G + G % 2  # in pairs: an odd row gets a zero group
        groups = torch.zeros(N, Gp, GROUP_SIZE, dtype=torch.uint8)
        groups[:, :G] = q.reshape(N, G, GROUP_SIZE)
        pairs = groups.reshape(N, Gp // 2, 2, GROUP_SIZE)
        self.q = (pairs[:, :, 0] | (pairs[:, :, 1] << 4)).contiguous()  # (N, Gp // 2, 32) uint8
        self.d = torch.zeros(N, Gp, dtype=torch.float16)
        self.m = torch.zeros(N, Gp, dtype=torch.float16)
        self.d[:, :G], self.m[:, :G] = scale, minimum
        self.bias = None if bias is None else bias.detach().float().contiguous()
        self.shape = (int(N), int(K))
        self.kernel = kernel
        self.struct = _Matrix(
            self.q.data_ptr(),
            self.d.data_ptr(),
            self.m.data_ptr(),
            0 if self.bias is None else self.bias.data_ptr(),
            N,
            K,
            Gp,
        )

    def dequantize(self) -> torch.Tensor:
        """(N, K) float32: the weights the kernel multiplies by, d * q + m from its own layout."""
        N, K = self.shape
        pairs = self.q.reshape(N, -1, GROUP_SIZE)  # (N, Gp // 2, 32)
        q = torch.stack((pairs & 0x0F, pairs >> 4), dim=2).reshape(N, -1, GROUP_SIZE)  # (N, Gp, 32)
        w = q.float() * self.d.float()[..., None] + self.m.float()[..., None]  # (N, Gp, 32)
        return w.reshape(N, -1)[:, :K]

    @property
    def nbytes(self) -> int:
        """Memory of the kernel's form, which is also what one call reads."""
        return sum(t.numel() * t.element_size() for t in (self.q, self.d, self.m))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:  # (K,) float32 -> (N,) float32, bias added
        x = x.detach().float().contiguous()
        out = torch.empty(self.shape[0])
        rc = self.kernel.library.q4_gemv(
            x.data_ptr(), self.shape[1], self.struct.q, self.struct.d, self.struct.m, self.shape[0],
            self.struct.Gp, out.data_ptr(),
        )  # fmt: skip
        if rc != 0:
            raise ValueError(f"q4_gemv refused a ({self.shape[0]}, {self.shape[1]}) call")
        return out if self.bias is None else out + self.bias
