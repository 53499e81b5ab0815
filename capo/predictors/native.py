"""Closed-loop sampling kernels: the arithmetic between torch's kernels compiled, the kernels torch's.

R2P2's decoder loop (:func:`capo.predictors.r2p2.decode_steps`) and the GRU cells of both learned
models cost many small torch operations per step; at a few hundred rows each is dominated by its
fixed cost (dispatch, allocation, iterator set-up), not by its arithmetic. The functions here give
the same numbers, bit for bit, with few calls:

- every matrix product (the same BLAS call on the same shapes and layouts) and every transcendental
  function (``exp``, ``tanh``, ``sigmoid``, ``cosh``, ``cos``, ``sinh``, ``sin``, ``sqrt``) is still
  torch's. ``cosh``, ``sinh`` and ``sigmoid`` round differently in their vectorised body and in their
  scalar tail (the last ``n mod 16`` elements on AVX2), so they run on tensors of the same length and
  layout as before; ``exp``, ``tanh``, ``cos``, ``sin`` and ``sqrt`` (MKL's vector maths, not
  correctly rounded) round alike wherever an element lies, so their calls may be merged;
- everything else (additions, products, quotients, minima, ``remainder``, selections) is IEEE
  single-precision arithmetic, exact given its operands and their order: the C code below performs
  the same operations on the same operands in the same order, compiled without contraction into
  fused multiply-adds (``-ffp-contract=off``) and without ``-ffast-math``.

The equality holds on one torch thread, as grid workers run (``capo.grid.cells.CELL_THREADS``): with
more, torch's kernels split their work between threads where the two paths' tensors differ in shape,
and may round differently; the predictors take these kernels on one thread only.

The library is compiled once per source text with the system C compiler (``$CC``, else ``cc``)
into ``$CAPO_CACHE`` (default ``~/.cache/capo``); without a working compiler, or with
``CAPO_NATIVE=0``, :func:`available` is false and the predictors keep their torch path.
tests/predictors/test_native_kernels.py checks the equality.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Callable, Optional

import torch
from torch import Tensor

log = logging.getLogger("capo")

# Each function is one stretch of decode_steps between two torch kernels, written operation for
# operation as decode_steps writes it (the comments name the torch expression).
_SOURCE = r"""
#include <math.h>
#include <stdint.h>

/* The decoder's state and buffers (float32, contiguous) and its constants; mirrored by _Decoder. */
typedef struct {
    long r, steps, hidden, landmarks, seq_stride;
    float dt, width, landmark_x, half, spacing, ps, vs, cs, ds, ms, gain;
    float s0[4];
    float *h, *hn, *seq, *p1, *p2, *oxy, *z, *out, *feats, *earg, *ev, *targ, *tv, *gi, *gh, *nw, *raw, *root, *mu,
          *ch, *co, *sh, *sn, *e;
} Decoder;

/* torch.minimum: NaN propagates; ties only occur between equal non-negative numbers here. */
static inline float tmin(float a, float b) {
    if (a != a) return a;
    if (b != b) return b;
    return a < b ? a : b;
}

/* torch.remainder for floats: fmod, moved into the divisor's sign. */
static inline float tremainder(float a, float b) {
    float mod = fmodf(a, b);
    if ((mod != 0.0f) && ((b < 0.0f) != (mod < 0.0f))) mod += b;
    return mod;
}

/* one_step_features up to its exp and tanh, for row i: feats columns 0-5 and 8; earg[i] (curb) and
   earg[r + i] (landmark) the exp arguments; targ[i] the tanh argument. */
static inline void features_open_row(const Decoder *d, long i) {
    float rx = d->p1[2 * i], ry = d->p1[2 * i + 1];
    float x = rx + d->oxy[2 * i];                        /* rel[..., 0] + origin[..., 0] */
    float y = ry + d->oxy[2 * i + 1];                    /* rel[..., 1] + (origin[..., 1] - y_curb_right) */
    float vx = (rx - d->p2[2 * i]) / d->dt;              /* (rel - prev) / dt */
    float vy = (ry - d->p2[2 * i + 1]) / d->dt;
    float curb = tmin(fabsf(y), fabsf(y - d->width));    /* minimum(y.abs(), (y - width).abs()) */
    float depth = tmin(y, d->width - y);                 /* minimum(y, width - y) */
    float *f = d->feats + 10 * i;
    f[0] = rx / d->ps;                                   /* rel / position_scale */
    f[1] = ry / d->ps;
    f[2] = vx / d->vs;                                   /* vel / velocity_scale */
    f[3] = vy / d->vs;
    f[4] = y / d->ps;                                    /* y / position_scale */
    f[5] = (y - d->width) / d->ps;                       /* (y - width) / position_scale */
    d->earg[i] = -curb / d->cs;                          /* exp(-curb / curb_scale) */
    d->targ[i] = depth / d->cs;                          /* tanh(depth / curb_scale) */
    if (d->landmarks) {
        /* remainder(x - landmark_x + half, landmark_spacing) - half */
        float landmark = tremainder((x - d->landmark_x) + d->half, d->spacing) - d->half;
        f[8] = landmark / d->half;                       /* offset */
        d->earg[d->r + i] = -fabsf(landmark) / d->ds;    /* exp(-landmark.abs() / door_scale) */
    } else {
        f[8] = 0.0f;                                     /* zeros_like(x) */
        f[9] = 0.0f;
    }
}

void features_open(const Decoder *d) {
    for (long i = 0; i < d->r; i++) features_open_row(d, i);
}

/* the torch.cat of _features: columns 6 (curb proximity), 7 (on-road), 9 (landmark proximity). */
void features_close(const Decoder *d) {
    for (long i = 0; i < d->r; i++) {
        float *f = d->feats + 10 * i;
        f[6] = d->ev[i];
        f[7] = d->tv[i];
        if (d->landmarks) f[9] = d->ev[d->r + i];
    }
}

/* gru_cell: chunked_hgates[0].add_(chunked_igates[0]), chunked_hgates[1].add_(chunked_igates[1]). */
void gates_open(const Decoder *d) {
    long w = 3 * d->hidden, n = 2 * d->hidden;
    for (long i = 0; i < d->r; i++) {
        const float *restrict gi = d->gi + w * i;
        float *restrict gh = d->gh + w * i;
        for (long j = 0; j < n; j++) gh[j] = gh[j] + gi[j];
    }
}

/* gru_cell: chunked_igates[2].add(chunked_hgates[2].mul_(reset_gate)), before tanh_. */
void new_gate_open(const Decoder *d) {
    long w = 3 * d->hidden, n = d->hidden;
    for (long i = 0; i < d->r; i++) {
        const float *restrict gi = d->gi + w * i, *restrict gh = d->gh + w * i;
        float *restrict nw = d->nw + n * i;
        for (long j = 0; j < n; j++) {
            float scaled = gh[2 * n + j] * gh[j];
            nw[j] = gi[2 * n + j] + scaled;
        }
    }
}

/* gru_cell: (hidden - new_gate).mul_(input_gate).add_(new_gate) into hn (which may be h) and, if
   seq is set, into seq too (rows seq_stride apart). */
void hidden_close(const Decoder *d) {
    long w = 3 * d->hidden, n = d->hidden;
    for (long i = 0; i < d->r; i++) {
        const float *gh = d->gh + w * i, *nw = d->nw + n * i, *h = d->h + n * i;
        float *hn = d->hn + n * i;
        for (long j = 0; j < n; j++) {
            float t = h[j] - nw[j];
            t = t * gh[n + j];
            hn[j] = t + nw[j];
        }
        if (d->seq)
            for (long j = 0; j < n; j++) d->seq[d->seq_stride * i + j] = hn[j];
    }
}

/* flow_head's s = s0 + log_scale_gain * raw[..., 2:], for row i. */
static inline void head_s(const Decoder *d, long i, float *s00, float *s01, float *s10, float *s11) {
    const float *q = d->raw + 6 * i;
    *s00 = d->s0[0] + d->gain * q[2];
    *s01 = d->s0[1] + d->gain * q[3];
    *s10 = d->s0[2] + d->gain * q[4];
    *s11 = d->s0[3] + d->gain * q[5];
}

/* expm2 up to its transcendental functions: root = where(small, 1, |x|) (then sqrt_), mu. */
void head_open(const Decoder *d) {
    for (long i = 0; i < d->r; i++) {
        float a, b, c, dd;                               /* s[..., 0, 0], [0, 1], [1, 0], [1, 1] */
        head_s(d, i, &a, &b, &c, &dd);
        float half = 0.5f * (a - dd);
        float x = half * half + b * c;
        d->mu[i] = 0.5f * (a + dd);
        d->root[i] = fabsf(x) < 1e-4f ? 1.0f : fabsf(x);
    }
}

/* the rest of expm2, S_t = 2 S_{t-1} - S_{t-2} + m_t + e^{s_t} z_t into out[:, t], the state moved
   on and, before another step, its features up to their exp and tanh. */
void step_close(const Decoder *d, long t) {
    for (long i = 0; i < d->r; i++) {
        const float *q = d->raw + 6 * i;
        float a, b, c, dd;                               /* s[..., 0, 0], [0, 1], [1, 0], [1, 1] */
        head_s(d, i, &a, &b, &c, &dd);
        float half = 0.5f * (a - dd);
        float x = half * half + b * c;
        int small = fabsf(x) < 1e-4f;
        int pos = x > 0.0f;
        float cosine = pos ? d->ch[i] : d->co[i];
        float sine = (pos ? d->sh[i] : d->sn[i]) / d->root[i];
        if (small) {
            cosine = (1.0f + x / 2.0f) + x * x / 24.0f;
            sine = (1.0f + x / 6.0f) + x * x / 120.0f;
        }
        float ec = d->e[i] * cosine, es = d->e[i] * sine;
        float e00 = ec + es * half, e01 = es * b, e10 = es * c, e11 = ec - es * half;
        const float *zt = d->z + 2 * (i * d->steps + t);
        float b0 = 0.0f, b1 = 0.0f;                      /* bmm: acc = 0; acc += s2[k] * m1[k][j] */
        b0 += e00 * zt[0];
        b0 += e01 * zt[1];
        b1 += e10 * zt[0];
        b1 += e11 * zt[1];
        float m0 = d->ms * q[0], m1 = d->ms * q[1];      /* mean_scale * raw[..., :2] */
        float *p1 = d->p1 + 2 * i, *p2 = d->p2 + 2 * i;
        float n0 = ((2.0f * p1[0] - p2[0]) + m0) + b0;   /* 2 * prev1 - prev2 + m + (e^s @ z)[..., 0] */
        float n1 = ((2.0f * p1[1] - p2[1]) + m1) + b1;
        float *o = d->out + 2 * (i * d->steps + t);
        o[0] = n0;
        o[1] = n1;
        p2[0] = p1[0];
        p2[1] = p1[1];
        p1[0] = n0;
        p1[1] = n1;
        if (t + 1 < d->steps) features_open_row(d, i);
    }
}

/* The matrix product of MKL's sgemm for 4 or more rows (checked by chain_matches_torch): each entry
   the chain acc = fma(a[q], w[q], acc) over q = 0..k-1 from acc = 0. acc [m, n] = a [m, k] (rows lda
   apart) times wt [k, n]. Each acc[j] is updated in q order, so vectorising over j keeps the chain. */
#if defined(__x86_64__) && defined(__GNUC__)
__attribute__((target_clones("fma", "default")))
#endif
void chain_product(long m, long k, long n, const float *a, long lda, const float *wt, float *acc) {
    enum { BLOCK = 64 };  /* columns kept in registers over the whole chain */
    for (long i = 0; i < m; i++) {
        const float *ai = a + lda * i;
        for (long j0 = 0; j0 < n; j0 += BLOCK) {
            float t[BLOCK];
            long width = n - j0 < BLOCK ? n - j0 : BLOCK;
            for (long j = 0; j < BLOCK; j++) t[j] = 0.0f;
            if (width == BLOCK) {
                for (long q = 0; q < k; q++)
                    for (long j = 0; j < BLOCK; j++) t[j] = fmaf(ai[q], wt[n * q + j0 + j], t[j]);
            } else {
                for (long q = 0; q < k; q++)
                    for (long j = 0; j < width; j++) t[j] = fmaf(ai[q], wt[n * q + j0 + j], t[j]);
            }
            for (long j = 0; j < width; j++) acc[n * i + j0 + j] = t[j];
        }
    }
}

/* gi [m, n] = the chain of acc [m, n] continued over the inputs x [e] (the same for every row) with
   the weight rows wt [e, n], then + bias [n]: the rest of a product whose first k inputs are acc's,
   then F.linear's bias, added after the product. */
#if defined(__x86_64__) && defined(__GNUC__)
__attribute__((target_clones("fma", "default")))
#endif
void chain_finish(long m, long n, long e, const float *x, const float *wt, const float *acc, const float *bias,
                  float *gi) {
    for (long i = 0; i < m; i++) {
        const float *restrict src = acc + n * i;
        float *restrict dst = gi + n * i;
        for (long j = 0; j < n; j++) dst[j] = src[j];
        for (long q = 0; q < e; q++)
            for (long j = 0; j < n; j++) dst[j] = fmaf(x[q], wt[n * q + j], dst[j]);
        for (long j = 0; j < n; j++) dst[j] = dst[j] + bias[j];
    }
}

/* scenarios.noise.splitmix64 on int64 bits: wrapping products, its two arithmetic shifts, one logical. */
static inline uint64_t splitmix64(uint64_t x) {
    uint64_t z = x + 0x9E3779B97F4A7C15ull;
    z = (z ^ (uint64_t)((int64_t)z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (uint64_t)((int64_t)z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

/* CounterNoise.uniform at counters start[r] + c (c < width) of the stream keyed base[r]: the hash, its
   top 53 bits as a double, + 0.5, / 2^53, rounded to float. */
void counter_uniform(long rows, long width, const int64_t *base, const int64_t *start, float *out) {
    for (long r = 0; r < rows; r++)
        for (long c = 0; c < width; c++) {
            uint64_t counter = (uint64_t)start[r] + (uint64_t)c;
            uint64_t bits = splitmix64((uint64_t)base[r] + counter * 0x9E3779B97F4A7C15ull);
            out[width * r + c] = (float)(((double)(bits >> 11) + 0.5) / 9007199254740992.0);
        }
}

/* out [batch, t, cols] = l [t, t] @ x [batch, t, cols] (x's strides xb, xt, xc) as torch's batched
   product of these sizes sums (checked by tril_matches_torch): acc = 0, then acc += l[i][q] * x[q]
   for q = 0..t-1, each product rounded. The t sums of a column advance together (vectorised over i),
   each still in q order. lt [t, t] is l transposed. */
void weighted_sums(long batch, long t, long cols, const float *lt, const float *x, long xb, long xt, long xc,
                   float *out) {
    float acc[t];
    for (long b = 0; b < batch; b++)
        for (long c = 0; c < cols; c++) {
            const float *xv = x + xb * b + xc * c;
            for (long i = 0; i < t; i++) acc[i] = 0.0f;
            for (long q = 0; q < t; q++) {
                float xq = xv[xt * q];
                const float *restrict lq = lt + t * q;
                for (long i = 0; i < t; i++) {
                    float product = lq[i] * xq;
                    acc[i] = acc[i] + product;
                }
            }
            for (long i = 0; i < t; i++) out[(b * t + i) * cols + c] = acc[i];
        }
}
"""

_FLAGS = ("-O3", "-shared", "-fPIC", "-fno-fast-math", "-ffp-contract=off", "-fno-math-errno")
_BUFFERS = ("h", "hn", "seq", "p1", "p2", "oxy", "z", "out", "feats", "earg", "ev", "targ", "tv", "gi", "gh", "nw",
            "raw", "root", "mu", "ch", "co", "sh", "sn", "e")
_CONSTANTS = ("dt", "width", "landmark_x", "half", "spacing", "ps", "vs", "cs", "ds", "ms", "gain")


class _Decoder(ctypes.Structure):
    """The C ``Decoder``: sizes, constants (float32, as torch rounds a Python float for a float32 tensor),
    ``s0`` and the buffer addresses."""

    _fields_ = ([(name, ctypes.c_long) for name in ("r", "steps", "hidden", "landmarks", "seq_stride")]
                + [(name, ctypes.c_float) for name in _CONSTANTS] + [("s0", ctypes.c_float * 4)]
                + [(name, ctypes.c_void_p) for name in _BUFFERS])


_KERNELS = ("features_open", "features_close", "gates_open", "new_gate_open", "hidden_close", "head_open")


def _cache_dir() -> Path:
    return Path(os.environ.get("CAPO_CACHE") or Path.home() / ".cache" / "capo")


@functools.cache
def _library() -> Optional[ctypes.CDLL]:
    """The compiled library (built on first use, then loaded from the cache); None if it cannot be built."""
    if os.environ.get("CAPO_NATIVE", "1") == "0":
        return None
    compiler = os.environ.get("CC", "cc")
    key = hashlib.sha256("\n".join([_SOURCE, compiler, *_FLAGS]).encode()).hexdigest()[:16]
    path = _cache_dir() / f"capo_native_{key}.so"
    try:
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
                src, lib = Path(tmp) / "decoder.c", Path(tmp) / "decoder.so"
                src.write_text(_SOURCE)
                subprocess.run([compiler, *_FLAGS, str(src), "-o", str(lib), "-lm"], check=True,
                               capture_output=True, timeout=120)
                os.replace(lib, path)  # atomic: a concurrent worker never loads a half-written file
        library = ctypes.CDLL(str(path))
        for name in _KERNELS:
            getattr(library, name).argtypes, getattr(library, name).restype = [ctypes.c_void_p], None
        library.step_close.argtypes, library.step_close.restype = [ctypes.c_void_p, ctypes.c_long], None
        library.chain_product.argtypes = [ctypes.c_long] * 3 + [ctypes.c_void_p, ctypes.c_long] + [ctypes.c_void_p] * 2
        library.chain_finish.argtypes = [ctypes.c_long] * 3 + [ctypes.c_void_p] * 5
        library.counter_uniform.argtypes = [ctypes.c_long] * 2 + [ctypes.c_void_p] * 3
        library.weighted_sums.argtypes = [ctypes.c_long] * 3 + [ctypes.c_void_p] * 2 + [ctypes.c_long] * 3 + [
            ctypes.c_void_p]
        library.weighted_sums.restype = None
        library.chain_product.restype = library.chain_finish.restype = library.counter_uniform.restype = None
    except (OSError, subprocess.SubprocessError, AttributeError) as err:
        log.debug("compiled sampling kernels unavailable (%s); the predictors keep their torch path", err)
        return None
    return library


def available() -> bool:
    """Whether the compiled kernels can run here."""
    return _library() is not None


def _gru_cell(lib: ctypes.CDLL, d: int, h: Tensor, b_hh: Tensor, w_hh_t: Tensor, gh: Tensor, gates: Tensor,
              nw: Tensor) -> None:
    """torch.gru_cell of the Decoder's ``h`` [R, H] (also passed here) into its ``hn``, the input gates
    already in its ``gi`` [R, 3H]; ``gates`` is ``gh[:, :2H]``, the reset and input gates."""
    torch.addmm(b_hh, h, w_hh_t, out=gh)
    lib.gates_open(d)
    gates.sigmoid_()  # rows of 2H: every element in sigmoid's vectorised body, as in gru_cell's [R, H] chunks
    lib.new_gate_open(d)
    nw.tanh_()
    lib.hidden_close(d)


def counter_uniform(base: Tensor, start: Tensor, width: int) -> Tensor:
    """``scenarios.noise.CounterNoise``'s uniforms [rows, width] (float32) at counters ``start[r] + c`` of
    the stream whose key is ``base[r]`` (int64 [rows], the ``splitmix64`` of episode key and stream): the
    same integer hash and the same exact conversions, bit for bit. Raises ``RuntimeError`` when
    :func:`available` is false."""
    lib = _library()
    if lib is None:
        raise RuntimeError("the compiled sampling kernels are not available (no C compiler, or CAPO_NATIVE=0)")
    base, start = base.to(torch.int64).contiguous(), start.to(torch.int64).contiguous()
    out = torch.empty(base.shape[0], width)
    if out.numel():
        lib.counter_uniform(base.shape[0], width, base.data_ptr(), start.data_ptr(), out.data_ptr())
    return out


def weighted_sums(weights: Tensor, x: Tensor) -> Tensor:
    """``weights @ x``: weights [T, T] (mostly lower-triangular, e.g. the attention decoder's lags), x
    [..., T, C] (any strides) -> [..., T, C] contiguous, with the numbers of torch's product where
    :func:`tril_matches_torch` (otherwise torch's product itself). Raises ``RuntimeError`` when
    :func:`available` is false."""
    lib = _library()
    if lib is None:
        raise RuntimeError("the compiled sampling kernels are not available (no C compiler, or CAPO_NATIVE=0)")
    if not tril_matches_torch() or x.dtype != torch.float32 or x.dim() < 2:
        return weights @ x
    lead, (t, cols) = x.shape[:-2], x.shape[-2:]
    flat = x.reshape(-1, t, cols)  # a view for a sliced last dimension: the strides go to the kernel
    w = weights.to(torch.float32).t().contiguous()
    out = torch.empty(flat.shape[0], t, cols)
    if out.numel():
        lib.weighted_sums(flat.shape[0], t, cols, w.data_ptr(), flat.data_ptr(), *flat.stride(), out.data_ptr())
    return out.view(*lead, t, cols)


@functools.cache
def tril_matches_torch() -> bool:
    """Whether torch's product of a [T, T] weight matrix with a batch of [T, C] matrices sums as
    ``weighted_sums`` does (products rounded, added in order from 0); checked once on random batches."""
    lib = _library()
    if lib is None:
        return False
    g = torch.Generator().manual_seed(20261218)
    for t, batch, cols in ((30, 40, 2), (7, 3, 2), (30, 9, 1)):
        lag = torch.arange(t)[:, None] - torch.arange(t)[None, :] + 1.0
        lag = torch.where(lag > 0, lag, torch.zeros_like(lag))
        for weights in (lag, lag.square()):
            x = torch.randn(batch, 3, t, 2 * cols, generator=g)[..., :cols]
            flat, w = x.reshape(-1, t, cols), weights.t().contiguous()
            got = torch.empty(flat.shape[0], t, cols)
            lib.weighted_sums(flat.shape[0], t, cols, w.data_ptr(), flat.data_ptr(), *flat.stride(), got.data_ptr())
            if not torch.equal(got.view_as(x), weights @ x):
                log.debug("torch's batched product does not sum in order here: the decoder keeps it")
                return False
    return True


def input_projection(inputs: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """torch.gru's input projection of every step at once: time-major inputs [P, M, F] -> [P, M, 3H].

    ``torch.gru`` applies ``F.linear`` to its time-major view of batch-first inputs, which folds the
    steps into one matrix product and adds the bias after it; for any layout of ``inputs`` this is
    that product and that addition.
    """
    p, m, f = inputs.shape
    return torch.mm(inputs.contiguous().view(p * m, f), weight.t()).add_(bias).view(p, m, weight.shape[0])


def gru_sequence(inputs: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor, h0: Tensor | None = None,
                 outputs: bool = True, time_major: bool = False) -> Tensor:
    """A one-layer ``nn.GRU(batch_first=True)`` on inputs [M, P, F] (``time_major``: [P, M, F]) from ``h0``
    [M, H] (None: zeros).

    Returns its output [M, P, H] (``outputs``), contiguous, or its last state [M, H], with the numbers of
    ``torch.gru``: its input projection (:func:`input_projection`), then per step the product of the state
    and the cell, as in ``gru_cell``. torch's output is a transposed view of a time-major array, which
    ``F.linear`` copies into this layout, multiplies and then adds its bias to: ``torch.mm`` on this
    output and ``add_`` of the bias give those numbers. Raises ``RuntimeError`` when :func:`available`
    is false.
    """
    x = inputs if time_major else inputs.transpose(0, 1)
    gi = input_projection(x, w_ih, b_ih) if x.shape[0] and x.shape[1] else None
    return _gru_steps(x.shape[1], x.shape[0], w_hh, b_hh, h0, outputs, lambda t: gi[t])  # type: ignore[index]


def gru_context_sequence(context: Tensor, step_inputs: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor,
                         b_hh: Tensor, h0: Tensor | None = None) -> Tensor:
    """:func:`gru_sequence` of the inputs ``[context_m, step_inputs_t]``: context [M, C] the same at every
    step, step_inputs [P, E] the same for every row -> output [M, P, H].

    torch.gru's input projection multiplies all P x M input rows; on one thread its sgemm (4 rows or
    more) sums each entry as one chain of fused multiply-adds in input order, so the chain over the
    context is computed once per row and continued over each step's inputs: the same numbers, P times
    fewer products. Where the chain is not torch's product (:func:`chain_matches_torch`), on more than
    one thread (sgemm splits the rows between threads, and a share of fewer than 4 rows takes another
    kernel) or with fewer than 4 rows, the inputs are built and projected as torch does.
    """
    lib = _library()
    if lib is None:
        raise RuntimeError("the compiled sampling kernels are not available (no C compiler, or CAPO_NATIVE=0)")
    (m, c), (steps, e) = context.shape, step_inputs.shape
    if not (steps * m >= 4 and torch.get_num_threads() == 1 and chain_matches_torch()):
        inputs = torch.cat([context[None].expand(steps, -1, -1), step_inputs[:, None].expand(-1, m, -1)], dim=-1)
        return gru_sequence(inputs, w_ih, w_hh, b_ih, b_hh, h0=h0, time_major=True)
    n = w_ih.shape[0]
    wt = w_ih.t().contiguous()  # [C + E, 3H]
    ctx = context.contiguous()
    x = step_inputs.contiguous()
    acc, gi, bias = torch.empty(m, n), torch.empty(m, n), b_ih.contiguous()
    lib.chain_product(m, c, n, ctx.data_ptr(), c, wt.data_ptr(), acc.data_ptr())
    tail = wt[c:]

    def project(t: int) -> Tensor:
        lib.chain_finish(m, n, e, x[t].data_ptr(), tail.data_ptr(), acc.data_ptr(), bias.data_ptr(), gi.data_ptr())
        return gi

    return _gru_steps(m, steps, w_hh, b_hh, h0, True, project)


@functools.cache
def chain_matches_torch() -> bool:
    """Whether torch's one-thread float32 matrix product of 4 or more rows is the fused multiply-add chain
    of ``chain_product`` here (MKL's sgemm on x86 is); checked once, on one thread, on random products
    of several shapes."""
    lib = _library()
    if lib is None:
        return False
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _chain_probe(lib)
    finally:
        torch.set_num_threads(threads)


def _chain_probe(lib: ctypes.CDLL) -> bool:
    g = torch.Generator().manual_seed(20261217)
    for rows, k, n in ((4, 65, 192), (7, 10, 192), (30, 65, 192), (97, 64, 192), (1500, 65, 192)):
        a, w = torch.randn(rows, k, generator=g), torch.randn(n, k, generator=g)
        got, wt = torch.empty(rows, n), w.t().contiguous()
        lib.chain_product(rows, k, n, a.data_ptr(), k, wt.data_ptr(), got.data_ptr())
        if not torch.equal(got, torch.mm(a, w.t())):
            log.debug("torch's matrix product is not a fused multiply-add chain here: context GRUs project every row")
            return False
    return True


def _gru_steps(m: int, steps: int, w_hh: Tensor, b_hh: Tensor, h0: Tensor | None, outputs: bool,
               projection: Callable[[int], Tensor]) -> Tensor:
    """The GRU's steps given ``projection(t)``, step t's input gates [M, 3H] (contiguous): the output
    [M, P, H] (``outputs``) or the last state [M, H]."""
    lib = _library()
    if lib is None:
        raise RuntimeError("the compiled sampling kernels are not available (no C compiler, or CAPO_NATIVE=0)")
    hidden = w_hh.shape[1]
    h = torch.zeros(m, hidden) if h0 is None else h0.clone(memory_format=torch.contiguous_format)
    seq = torch.empty(m, steps, hidden) if outputs else None
    if m == 0 or steps == 0:
        return seq if seq is not None else h
    gh, nw = torch.empty(m, 3 * hidden), torch.empty(m, hidden)
    gates = gh[:, :2 * hidden]
    state = _Decoder(r=m, hidden=hidden, h=h.data_ptr(), hn=h.data_ptr(), gh=gh.data_ptr(), nw=nw.data_ptr(),
                     seq_stride=steps * hidden)
    d, w_hh_t = ctypes.addressof(state), w_hh.t()
    for t in range(steps):
        state.gi = projection(t).data_ptr()
        if seq is not None:
            state.seq = seq[:, t].data_ptr()
        _gru_cell(lib, d, h, b_hh, w_hh_t, gh, gates, nw)  # the state in place: the cell is elementwise
    return seq if seq is not None else h


def decode_steps_native(h: Tensor, prev2: Tensor, prev1: Tensor, origin: Tensor, z: Tensor, w_ih: Tensor,
                        w_hh: Tensor, b_ih: Tensor, b_hh: Tensor, head_w: Tensor, head_b: Tensor, s0: Tensor,
                        dt: float, y_curb_right: float, width: float, landmark_x: float,
                        landmark_spacing: Optional[float], position_scale: float, velocity_scale: float,
                        mean_scale: float, log_scale_gain: float, curb_scale: float,
                        door_scale: float) -> Tensor:
    """:func:`capo.predictors.r2p2.decode_steps` with ``step_wise`` and without the trace: rel [R, T, 2].

    The same arguments (float32 tensors, autograd off), plus the feature length scales ``curb_scale`` and
    ``door_scale`` [m] of ``_features``. Raises ``RuntimeError`` when :func:`available` is false.
    """
    lib = _library()
    if lib is None:
        raise RuntimeError("the compiled sampling kernels are not available (no C compiler, or CAPO_NATIVE=0)")
    tensors = (h, prev2, prev1, origin, z, w_ih, w_hh, b_ih, b_hh, head_w, head_b, s0)
    if any(x.dtype != torch.float32 for x in tensors) or (torch.is_grad_enabled() and
                                                          any(x.requires_grad for x in tensors)):
        raise TypeError("decode_steps_native takes float32 tensors, autograd off")
    r, steps, hidden = z.shape[0], z.shape[1], h.shape[1]
    out = torch.empty(r, steps, 2)
    if r == 0 or steps == 0:
        return out
    landmarks = landmark_spacing is not None
    spacing = float(landmark_spacing) if landmarks else 1.0
    n_exp = 2 * r if landmarks else r  # the features' two exps in one call (exp rounds alike anywhere)
    h = h.clone(memory_format=torch.contiguous_format)
    buffers = dict(h=h, hn=h,
                   p1=prev1.clone(memory_format=torch.contiguous_format),
                   p2=prev2.clone(memory_format=torch.contiguous_format),
                   oxy=torch.stack([origin[:, 0], origin[:, 1] - y_curb_right], dim=-1),
                   z=z.contiguous(), out=out, feats=torch.zeros(r, 10), earg=torch.empty(n_exp),
                   ev=torch.empty(n_exp), gi=torch.empty(r, 3 * hidden), gh=torch.empty(r, 3 * hidden),
                   nw=torch.empty(r, hidden), raw=torch.empty(r, head_w.shape[0]),
                   **{name: torch.empty(r) for name in ("targ", "tv", "root", "mu", "ch", "co", "sh", "sn", "e")})
    state = _Decoder(r=r, steps=steps, hidden=hidden, landmarks=int(landmarks), dt=dt, width=width,
                     landmark_x=landmark_x, half=0.5 * spacing, spacing=spacing, ps=position_scale,
                     vs=velocity_scale, cs=curb_scale, ds=door_scale, ms=mean_scale, gain=log_scale_gain,
                     s0=(ctypes.c_float * 4)(*s0.reshape(4).tolist()),
                     **{name: buffers[name].data_ptr() for name in _BUFFERS if name in buffers})
    d = ctypes.addressof(state)
    b = buffers
    feats, earg, ev, targ, tv, gi, gh, nw, raw = (b[k] for k in ("feats", "earg", "ev", "targ", "tv", "gi", "gh",
                                                                  "nw", "raw"))
    h, root, mu, ch, co, sh, sn, e = (b[k] for k in ("h", "root", "mu", "ch", "co", "sh", "sn", "e"))
    gates = gh[:, :2 * hidden]
    w_ih_t, w_hh_t, head_w_t = w_ih.t(), w_hh.t(), head_w.t()
    lib.features_open(d)
    for t in range(steps):
        torch.exp(earg, out=ev)
        torch.tanh(targ, out=tv)
        lib.features_close(d)
        torch.addmm(b_ih, feats, w_ih_t, out=gi)
        _gru_cell(lib, d, h, b_hh, w_hh_t, gh, gates, nw)
        torch.addmm(head_b, h, head_w_t, out=raw)
        lib.head_open(d)
        root.sqrt_()
        torch.cosh(root, out=ch)
        torch.cos(root, out=co)
        torch.sinh(root, out=sh)
        torch.sin(root, out=sn)
        torch.exp(mu, out=e)
        lib.step_close(d, t)
    return out
