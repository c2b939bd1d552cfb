"""The numpy path's decoder, channels first: each layer one large float32 matrix product.

Arrays are (C, B, H, W) float32 ("channels first"), so a layer's matrix product has the
B * H * W pixels as its long side and writes its output in the next layer's layout.

- :class:`ConvCF`, a stride-1 SAME convolution. Where it has at least as many outputs as inputs:
  the k^2 shifted windows of the zero-padded input stacked (im2col; one (k^2 Cin, B H W) copy)
  times the (Cout, k^2 Cin) kernel. Where it has fewer (the 3-channel output layer), the kernel's
  k^2 taps times the input first, then the k^2 shifted products summed (:func:`_shifted_sum`),
  so that the large array is the small side's.
- :class:`ConvTransposeCF`, ``lax.conv_transpose`` with SAME padding, as a sub-pixel
  convolution: output pixel ``s p + r`` sums over input offsets j of ``x[p + j + lo]`` times one
  kernel tap (:func:`~dgcmjax.network.padding.subpixel_taps`). The k^2 taps times the input are
  one (k^2 Cout, Cin) x (Cin, pixels) product (each tap serves one phase and offset, so no
  structural zero is multiplied); each of the s^2 output phases is then the sum of its taps'
  shifted products, written into its pixels of the output.

Shifted sums read an array zero-padded to (rows, B, Hp, Wp) as a (rows, B * Hp * Wp) matrix, in
which moving an image by (dy, dx) pixels moves a column by ``dy * Wp + dx``: each term is one
contiguous slice of columns, and the columns whose window leaves its image are dropped at the
end. The padding is applied to the input before the product where it adds few pixels (large
maps), to the product otherwise (on a 2 x 2 map padding the input would quadruple the product).

:class:`DecoderCF` runs :class:`dgcmjax.network.flax_model.Decoder` with them. A level's
transposed convolution is linear in its input channels, so the geometry skips of the one input
decoded against B experiences go through it once (batch 1) and the result is added to every
experience's (the Flax model concatenates them B times). tests/test_numpy_decoder.py checks the
layers against ``lax``, tests/test_inference.py the decoder against the Flax model.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

from dgcmjax.network.padding import same_padding, subpixel_taps

COPY_COST = 10
"""About how many multiply-adds of a matrix product one float copied costs on this CPU (BLAS at
~30 G multiply-adds/s a core against ~3 G floats/s copied): a transposed convolution pads its
input, rather than its product, when the padding adds fewer than 1 / COPY_COST of Cin columns."""


class _Scratch(threading.local):
    """This thread's buffers for a layer's temporaries, one per role, reused by every layer and
    call (a decode of 10 experiences at 64 px makes about 90 MB of temporaries; allocated afresh
    each time, the system allocator hands most of them back to the kernel and takes them again,
    page faults that cost as much as the arithmetic). Grown to the largest request, kept for the
    thread's life. A role's buffer is only used inside one layer call, never returned."""

    def __init__(self) -> None:
        self.buffers: dict[str, np.ndarray] = {}

    def get(self, role: str, shape: tuple[int, ...], zero: bool = False) -> np.ndarray:
        """A float32 array of ``shape`` on the ``role`` buffer (its old contents, or zeros)."""
        size = int(np.prod(shape))
        buffer = self.buffers.get(role)
        if buffer is None or buffer.size < size:
            buffer = self.buffers[role] = np.empty(size, np.float32)
        out = buffer[:size].reshape(shape)
        if zero:
            out.fill(0.0)
        return out


_scratch = _Scratch()


def _joined(
    parts: Sequence[np.ndarray], before: int = 0, after: int = 0, role: str = "joined"
) -> np.ndarray:
    """The (C, B, H, W) ``parts`` (batch 1 broadcast) concatenated on channels and zero-padded
    by ``before`` and ``after`` pixels on both axes: (sum C, B, H + before + after, ...), on the
    scratch buffer ``role``."""
    C = sum(p.shape[0] for p in parts)
    B = max(p.shape[1] for p in parts)
    H, W = parts[0].shape[2:]
    out = _scratch.get(role, (C, B, H + before + after, W + before + after), zero=True)
    c = 0
    for p in parts:
        out[c : c + p.shape[0], :, before : before + H, before : before + W] = p
        c += p.shape[0]
    return out


def _shifted_sum(
    products: np.ndarray, terms: Sequence[tuple[int, int, int]], rows: int, pad: tuple[int, int]
) -> np.ndarray:
    """(rows, B, H, W): the sum over ``terms`` (t, dy, dx) of block t (rows ``t * rows`` on) of
    ``products`` (T rows, B, Hp, Wp), zero-padded by ``pad`` = (before, after) pixels on both
    axes, moved by (dy, dx): ``out[:, b, y, x] = sum products[t-block, b, y + dy, x + dx]``
    (a view of the scratch buffer "sum": use it before the next call)."""
    _, B, Hp, Wp = products.shape
    H, W = Hp - sum(pad), Wp - sum(pad)
    n = B * Hp * Wp - (Hp - H) * Wp - (Wp - W)  # the columns whose windows can be in bounds
    flat = products.reshape(products.shape[0], -1)
    (t, dy, dx), *rest = terms
    shift = dy * Wp + dx
    out = _scratch.get("sum", (rows, B * Hp * Wp))
    head = out[:, :n]
    np.copyto(head, flat[t * rows : (t + 1) * rows, shift : shift + n])
    for t, dy, dx in rest:
        shift = dy * Wp + dx
        head += flat[t * rows : (t + 1) * rows, shift : shift + n]
    return out.reshape(rows, B, Hp, Wp)[:, :, :H, :W]


class ConvCF:
    """A stride-1 SAME convolution of odd kernel size k, channels first, with bias."""

    def __init__(self, kernel: np.ndarray, bias: np.ndarray) -> None:
        """kernel: (k, k, Cin, Cout) HWIO float32 (batch norm folded in). bias: (Cout,)."""
        k, _, cin, cout = kernel.shape
        if k % 2 != 1:
            raise ValueError(f"ConvCF takes odd kernels, got {k}")
        self.k, self.cin, self.cout = k, cin, cout
        self.im2col = cout >= cin
        if self.im2col:  # (Cout, k k Cin): column (dy k + dx) Cin + ci
            matrix = kernel.reshape(k * k * cin, cout).T
        else:  # (k k Cout, Cin): row (dy k + dx) Cout + co
            matrix = kernel.transpose(0, 1, 3, 2).reshape(k * k * cout, cin)
        self.matrix = np.ascontiguousarray(matrix, np.float32)
        self.bias = np.asarray(bias, np.float32).reshape(cout, 1, 1, 1)

    def __call__(self, x: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """(Cin, B, H, W) (or parts of it to concatenate on channels) -> (Cout, B, H, W)."""
        parts = [x] if isinstance(x, np.ndarray) else list(x)
        k, cin, cout = self.k, self.cin, self.cout
        H, W = parts[0].shape[2:]
        pad = same_padding(H, k, 1)[0]
        xp = _joined(parts, pad, k - 1 - pad)
        B = xp.shape[1]
        if not self.im2col:
            products = _scratch.get("products", (k * k * cout, *xp.shape[1:]))
            np.matmul(self.matrix, xp.reshape(cin, -1), out=products.reshape(k * k * cout, -1))
            terms = [(dy * k + dx, dy, dx) for dy in range(k) for dx in range(k)]
            return _shifted_sum(products, terms, cout, (pad, k - 1 - pad)) + self.bias
        patches = _scratch.get("patches", (k, k, cin, B, H, W))
        for dy in range(k):
            for dx in range(k):
                patches[dy, dx] = xp[:, :, dy : dy + H, dx : dx + W]
        out = self.matrix @ patches.reshape(k * k * cin, -1)
        out += self.bias.reshape(cout, 1)
        return out.reshape(cout, B, H, W)


class ConvTransposeCF:
    """``lax.conv_transpose(x, kernel, (s, s), "SAME")`` (HWIO kernel, not flipped), channels
    first, with bias (see the module docstring)."""

    def __init__(self, kernel: np.ndarray, bias: np.ndarray | None, stride: int) -> None:
        """kernel: (k, k, Cin, Cout) float32. bias: (Cout,), or None for none."""
        k, _, cin, cout = kernel.shape
        self.k, self.cin, self.cout, self.stride = k, cin, cout, stride
        taps, lo = subpixel_taps(k, stride)
        self.pad = (-lo, taps.shape[1] - 1 + lo)  # (before, after) an input axis
        # terms[ry][rx]: (tap, dy, dx) of output phase (ry, rx), tap ty k + tx at offset (dy, dx)
        self.terms = [
            [
                [
                    (ty * k + tx, dy, dx)
                    for dy, ty in enumerate(taps[ry].tolist())
                    for dx, tx in enumerate(taps[rx].tolist())
                    if ty != k and tx != k
                ]
                for rx in range(stride)
            ]
            for ry in range(stride)
        ]
        # (k k Cout, Cin): row (ty k + tx) Cout + co holds kernel[ty, tx, :, co].
        matrix = kernel.transpose(0, 1, 3, 2).reshape(-1, cin)
        self.matrix = np.ascontiguousarray(matrix, np.float32)
        self.bias = None if bias is None else np.asarray(bias, np.float32).reshape(cout, 1, 1, 1)

    def __call__(self, x: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """(Cin, B, H, W) (or parts to concatenate on channels) -> (Cout, B, s H, s W)."""
        parts = [x] if isinstance(x, np.ndarray) else list(x)
        s, cin, cout = self.stride, self.cin, self.cout
        H, W = parts[0].shape[2:]
        before, after = self.pad
        Hp, Wp = H + before + after, W + before + after
        rows = self.matrix.shape[0]
        if (Hp * Wp - H * W) * cin < COPY_COST * Hp * Wp:  # (COPY_COST)
            xp = _joined(parts, before, after)
            products = _scratch.get("products", (rows, *xp.shape[1:]))
            np.matmul(self.matrix, xp.reshape(cin, -1), out=products.reshape(rows, -1))
        else:
            x = _joined(parts)
            inner = _scratch.get("inner", (rows, *x.shape[1:]))
            np.matmul(self.matrix, x.reshape(cin, -1), out=inner.reshape(rows, -1))
            products = _scratch.get("products", (rows, x.shape[1], Hp, Wp), zero=True)
            products[:, :, before : before + H, before : before + W] = inner
        B = products.shape[1]
        out = np.empty((cout, B, H, s, W, s), np.float32)
        for ry in range(s):
            for rx in range(s):
                phase = out[:, :, :, ry, :, rx]
                terms = self.terms[ry][rx]
                if not terms:  # (a kernel smaller than its stride)
                    phase[...] = 0.0 if self.bias is None else self.bias
                elif self.bias is None:
                    phase[...] = _shifted_sum(products, terms, cout, self.pad)
                else:
                    np.add(_shifted_sum(products, terms, cout, self.pad), self.bias, out=phase)
        return out.reshape(cout, B, s * H, s * W)


def leaky_(x: np.ndarray, slope: float) -> np.ndarray:
    """Leaky ReLU of ``x`` in place (and returned)."""
    if 0.0 <= slope <= 1.0:
        return np.maximum(x, x * np.float32(slope), out=x)
    x[...] = np.where(x >= 0, x, x * np.float32(slope))
    return x


class DecoderCF:
    """The decoder's five levels (transposed convolution, convolution) and output convolution.

    ``ups``: per level the (5, 5, Cx + Cg + Cv, Cout) transposed kernel and its bias, input
    channels ordered as the Flax model concatenates them (the level's input x, the geometry skip,
    the VD-NOC skip); ``skip_channels``: per level (Cg, Cv). ``convs``, ``out``: (kernel, bias).
    """

    def __init__(
        self,
        ups: Sequence[tuple[np.ndarray, np.ndarray]],
        skip_channels: Sequence[tuple[int, int]],
        convs: Sequence[tuple[np.ndarray, np.ndarray]],
        out: tuple[np.ndarray, np.ndarray],
        slope: float,
    ) -> None:
        self.slope = slope
        self.ups_main: list[ConvTransposeCF] = []
        self.ups_geometry: list[ConvTransposeCF] = []
        for (kernel, bias), (cg, cv) in zip(ups, skip_channels, strict=True):
            cx = kernel.shape[2] - cg - cv
            main = np.concatenate([kernel[:, :, :cx], kernel[:, :, cx + cg :]], axis=2)
            self.ups_main.append(ConvTransposeCF(main, bias, 2))
            self.ups_geometry.append(ConvTransposeCF(kernel[:, :, cx : cx + cg], None, 2))
        self.convs = [ConvCF(k, b) for k, b in convs]
        self.out = ConvCF(*out)

    def __call__(
        self, x: np.ndarray, geometry_skips: Sequence[np.ndarray], vdnoc_skips: Sequence[np.ndarray]
    ) -> np.ndarray:
        """The decoder from the dense layer's output x (B, S/32, S/32, C0) and the skips (B or 1,
        h, w, C) NHWC, fine to coarse (geometry skips of batch 1 are every row's) ->
        tanh output (B, S, S, 3) float32."""
        h = x.transpose(3, 0, 1, 2)
        for level, (main, geometry, conv) in enumerate(
            zip(self.ups_main, self.ups_geometry, self.convs, strict=True)
        ):
            g = geometry_skips[4 - level].transpose(3, 0, 1, 2)
            v = vdnoc_skips[4 - level].transpose(3, 0, 1, 2)
            up = main([h, v])
            up += geometry(g)  # (batch 1: every row's)
            h = leaky_(conv(leaky_(up, self.slope)), self.slope)
        return np.ascontiguousarray(np.tanh(self.out(h)).transpose(1, 2, 3, 0))
