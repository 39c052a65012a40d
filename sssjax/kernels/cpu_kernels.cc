// Native CPU kernels for the U-Net's training step, called through the XLA FFI.
//
// Layouts are JAX's defaults for the U-Net: activations NHWC (B, H, W, C) row-major, kernels
// HWIO (3, 3, Cin, Cout).  Entry points:
//
//   sssjax_conv3x3_fwd   y[b,i,j,o]  = sum_{u,v,c} xp[b,i+u,j+v,c] * w[u,v,c,o]
//   sssjax_conv3x3_wgrad dw[u,v,c,o] = sum_{b,i,j} xp[b,i+u,j+v,c] * dy[b,i,j,o]
//   sssjax_conv3x3_fwd2, sssjax_conv3x3_wgrad2: the same for x = concat([x1, x2], channel axis),
//                        the concatenation done inside the kernels' padded copy
//   sssjax_matmul_tn     out[k,m]    = sum_n x[n,k] * dy[n,m]       (X^T DY: dense-layer kernel gradient)
//   sssjax_scale_shift_relu  y[b,h,w,c] = max(x[b,h,w,c] a[b,c] + s[b,c], 0)  (GroupNorm's affine + ReLU)
//   sssjax_scale_shift_relu_bwd  g = dy [y > 0]: dx = g a, da[b,c] = sum_hw g x, ds[b,c] = sum_hw g
//   sssjax_upsample2     2x bilinear upsampling, half-pixel centres, clamped edges:
//                        y[2i+a, 2j+e] = 9/16 x[i,j] + 3/16 x[i',j] + 3/16 x[i,j'] + 1/16 x[i',j'],
//                        i' = clamp(i - 1 + 2a), j' = clamp(j - 1 + 2e); sssjax_upsample2_bwd: its adjoint
//   sssjax_maxpool2      y[b,i,j,c]  = max_{a,e in {0,1}} x[b,2i+a,2j+e,c]
//   sssjax_maxpool2_bwd  dx[b,2i+a,2j+e,c] = dy[b,i,j,c] [x == y] / #ties  (jnp.max's gradient)
//   sssjax_packed_solve  the local refinement's per-pixel solve (sssjax.gather.solve_rows): from
//                        packed normal equations N (C, R(R+1)/2, n) (upper triangle row by row),
//                        q (C, R, n), the prior a (n, R, C) and a mask (n), per pixel and channel
//                        g = clip(1 + (a.q - a.Na) / ((1 + gd) a.Na + tiny), 0, 4), b = g a, then
//                        b += (N + lam I)^-1 (q - g N a), lam = sd mean(diag N) + tiny (Cholesky);
//                        out (n, R, C) = mask ? b : a.  16 pixels per vector: every operation of
//                        the factorisation and both substitutions is one vector operation.
//
// with xp the input zero-padded by one pixel on each side.  The conv's input gradient is the
// forward conv of dy with the flipped, transposed kernel (done by the caller), so fwd and wgrad
// give its whole VJP.  Cout (M) must be a multiple of 16 (the caller pads); Cin (K) is arbitrary.
//
// The conv and matmul kernels are register-blocked outer-product loops written with GCC vector
// extensions (one 16-float vector = one AVX-512 register; the compiler splits it on narrower
// ISAs), the accumulators held in registers across the reduction: the forward conv keeps a
// block of output pixels x output channels, the kernel gradient keeps a block of (Cin x Cout)
// kernel entries for one tap and streams pixels, a few rows at a time so that they stay in
// cache.  Runs on the calling thread: XLA CPU gives each host device its own thread.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using Buf = ffi::Buffer<ffi::F32>;
using Out = ffi::ResultBuffer<ffi::F32>;  // (not `Ret`: that would hide Bind().Ret<...>)

typedef float v16 __attribute__((vector_size(64), aligned(4)));

// Unaligned vector load/store (the type is declared 4-byte aligned).
inline v16 load(const float* p) { return *reinterpret_cast<const v16*>(p); }
inline void store(float* p, v16 v) { *reinterpret_cast<v16*>(p) = v; }

// Zero the one-pixel border of a padded (B, H + 2, W + 2, C) buffer (the interior is written
// by the copy).
void zero_border(float* xp, int64_t B, int64_t H, int64_t W, int64_t C) {
  const int64_t Wp = W + 2, Hp = H + 2, row = Wp * C;
  for (int64_t b = 0; b < B; ++b) {
    float* img = xp + b * Hp * row;
    std::memset(img, 0, sizeof(float) * row);                  // top row
    std::memset(img + (Hp - 1) * row, 0, sizeof(float) * row); // bottom row
    for (int64_t i = 1; i <= H; ++i) {
      std::memset(img + i * row, 0, sizeof(float) * C);                 // left pixel
      std::memset(img + i * row + (Wp - 1) * C, 0, sizeof(float) * C);  // right pixel
    }
  }
}

// Zero-padded copy: (B, H, W, C) -> (B, H + 2, W + 2, C).
void pad1(const float* x, int64_t B, int64_t H, int64_t W, int64_t C, float* xp) {
  const int64_t Wp = W + 2, Hp = H + 2;
  zero_border(xp, B, H, W, C);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t i = 0; i < H; ++i)
      std::memcpy(xp + ((b * Hp + i + 1) * Wp + 1) * C, x + (b * H + i) * W * C,
                  sizeof(float) * W * C);
}

// Zero-padded channel concatenation: (B, H, W, C1), (B, H, W, C2) -> (B, H + 2, W + 2, C1 + C2),
// the decoder's [skip, up] input built while padding (no separate concatenation pass).
void pad_cat(const float* __restrict__ x1, int64_t C1, const float* __restrict__ x2, int64_t C2,
             int64_t B, int64_t H, int64_t W, float* __restrict__ xp) {
  const int64_t Wp = W + 2, Hp = H + 2, C = C1 + C2;
  zero_border(xp, B, H, W, C);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t i = 0; i < H; ++i)
      for (int64_t j = 0; j < W; ++j) {
        float* __restrict__ out = xp + ((b * Hp + i + 1) * Wp + j + 1) * C;
        const int64_t p = (b * H + i) * W + j;
        for (int64_t c = 0; c < C1; ++c) out[c] = x1[p * C1 + c];
        for (int64_t c = 0; c < C2; ++c) out[C1 + c] = x2[p * C2 + c];
      }
}

// Per-thread scratch for the padded input, reused across calls: a fresh multi-megabyte buffer
// per call is an mmap whose pages fault in (and are zeroed by the kernel) every time. XLA CPU
// runs each host device's thunks on its own thread, so calls never share one.
float* scratch(size_t n) {
  thread_local std::vector<float> buf;
  if (buf.size() < n) buf.resize(n);
  return buf.data();
}

// One row block of the forward conv: output pixels (b, i, j0 .. j0 + JB), channels
// o0 .. o0 + 16 CB.  For each kernel row u and input channel c, the JB + 2 padded inputs of
// the block are broadcast once and each feeds the (up to) three outputs it touches through the
// three taps v: 3 CB kernel vectors + JB + 2 broadcasts per 3 JB CB multiply-adds.
template <int JB, int CB>
inline void fwd_block(const float* xp, const float* w, float* y, int64_t Wp, int64_t C,
                      int64_t O, int64_t row0, int64_t j0, int64_t o0, int64_t yrow) {
  v16 acc[JB][CB];
#pragma GCC unroll 16
  for (int jj = 0; jj < JB; ++jj)
#pragma GCC unroll 8
    for (int cb = 0; cb < CB; ++cb) acc[jj][cb] = v16{};
  for (int u = 0; u < 3; ++u) {
    const float* xrow = xp + ((row0 + u) * Wp + j0) * C;
    for (int64_t c = 0; c < C; ++c) {
      v16 wv[3][CB];
#pragma GCC unroll 3
      for (int v = 0; v < 3; ++v)
#pragma GCC unroll 8
        for (int cb = 0; cb < CB; ++cb) wv[v][cb] = load(w + ((u * 3 + v) * C + c) * O + o0 + 16 * cb);
#pragma GCC unroll 18
      for (int q = 0; q < JB + 2; ++q) {
        const float s = xrow[q * C + c];
#pragma GCC unroll 3
        for (int v = 0; v < 3; ++v) {
          const int jj = q - v;
          if (jj < 0 || jj >= JB) continue;
#pragma GCC unroll 8
          for (int cb = 0; cb < CB; ++cb) acc[jj][cb] += s * wv[v][cb];
        }
      }
    }
  }
#pragma GCC unroll 16
  for (int jj = 0; jj < JB; ++jj)
#pragma GCC unroll 8
    for (int cb = 0; cb < CB; ++cb) store(y + (yrow + j0 + jj) * O + o0 + 16 * cb, acc[jj][cb]);
}

// Pixel blocks of JB along each row; a remainder (W not a multiple of JB) in blocks of 8, 4,
// 2 and 1 pixels.
template <int JB, int CB>
void fwd_rows(const float* xp, const float* w, float* y, int64_t B, int64_t H, int64_t W,
              int64_t C, int64_t O, int64_t j_begin, int64_t j_end) {
  const int64_t Wp = W + 2, Hp = H + 2;
  for (int64_t b = 0; b < B; ++b)
    for (int64_t i = 0; i < H; ++i)
      for (int64_t o0 = 0; o0 < O; o0 += 16 * CB)
        for (int64_t j0 = j_begin; j0 + JB <= j_end; j0 += JB)
          fwd_block<JB, CB>(xp, w, y, Wp, C, O, b * Hp + i, j0, o0, (b * H + i) * W);
}

template <int JB, int CB>
void fwd(const float* xp, const float* w, float* y, int64_t B, int64_t H, int64_t W, int64_t C,
         int64_t O) {
  int64_t j = (W / JB) * JB;
  fwd_rows<JB, CB>(xp, w, y, B, H, W, C, O, 0, j);
  if constexpr (JB > 8) {
    if (W - j >= 8) { fwd_rows<8, CB>(xp, w, y, B, H, W, C, O, j, j + 8); j += 8; }
  }
  if constexpr (JB > 4) {
    if (W - j >= 4) { fwd_rows<4, CB>(xp, w, y, B, H, W, C, O, j, j + 4); j += 4; }
  }
  if constexpr (JB > 2) {
    if (W - j >= 2) { fwd_rows<2, CB>(xp, w, y, B, H, W, C, O, j, j + 2); j += 2; }
  }
  if constexpr (JB > 1) {
    if (W - j >= 1) { fwd_rows<1, CB>(xp, w, y, B, H, W, C, O, j, j + 1); j += 1; }
  }
}

// acc[ci][cb] += sum_{p < n} x[p * ldx + ci] * dy[p * ldd + 16 cb .. + 16]: the rank-n update
// of a CIB x 16 CB block of X^T DY, accumulators in registers, one pass over the n rows.
template <int CIB, int CB>
inline void tn_rows(v16 (&acc)[CIB][CB], const float* x, int64_t ldx, const float* dy,
                    int64_t ldd, int64_t n) {
  for (int64_t p = 0; p < n; ++p) {
    v16 d[CB];
#pragma GCC unroll 8
    for (int cb = 0; cb < CB; ++cb) d[cb] = load(dy + p * ldd + 16 * cb);
#pragma GCC unroll 16
    for (int ci = 0; ci < CIB; ++ci) {
      const float s = x[p * ldx + ci];
#pragma GCC unroll 8
      for (int cb = 0; cb < CB; ++cb) acc[ci][cb] += s * d[cb];
    }
  }
}

template <int CIB, int CB>
inline void acc_load(v16 (&acc)[CIB][CB], const float* out, int64_t ldo) {
#pragma GCC unroll 16
  for (int ci = 0; ci < CIB; ++ci)
#pragma GCC unroll 8
    for (int cb = 0; cb < CB; ++cb) acc[ci][cb] = load(out + ci * ldo + 16 * cb);
}

template <int CIB, int CB>
inline void acc_store(const v16 (&acc)[CIB][CB], float* out, int64_t ldo) {
#pragma GCC unroll 16
  for (int ci = 0; ci < CIB; ++ci)
#pragma GCC unroll 8
    for (int cb = 0; cb < CB; ++cb) store(out + ci * ldo + 16 * cb, acc[ci][cb]);
}

// Kernel gradient for one tap (u, v), input channels c0 .. c0 + CIB, output channels
// o0 .. o0 + 16 CB, over the pixels of rows [r0, r1) of image b.
template <int CIB, int CB>
inline void wgrad_block(const float* xp, const float* dy, float* dw, int64_t H, int64_t W,
                        int64_t C, int64_t O, int64_t b, int64_t r0, int64_t r1, int u, int v,
                        int64_t c0, int64_t o0) {
  const int64_t Wp = W + 2, Hp = H + 2;
  float* out = dw + ((u * 3 + v) * C + c0) * O + o0;
  v16 acc[CIB][CB];
  acc_load(acc, out, O);
  for (int64_t i = r0; i < r1; ++i)
    tn_rows(acc, xp + ((b * Hp + i + u) * Wp + v) * C + c0, C, dy + ((b * H + i) * W) * O + o0, O, W);
  acc_store(acc, out, O);
}

template <int CB>
void wgrad(const float* xp, const float* dy, float* dw, int64_t B, int64_t H, int64_t W,
           int64_t C, int64_t O) {
  std::memset(dw, 0, sizeof(float) * 9 * C * O);
  // Rows per chunk: ~256 pixels, so a chunk of xp and dy stays in L1/L2 across the taps.
  const int64_t rows = std::max<int64_t>(1, std::min<int64_t>(H, 256 / W));
  constexpr int CIB = 16 / CB > 4 ? 16 / CB : 4;  // 16 x 1, 8 x 2, 4 x 4 accumulators
  for (int64_t b = 0; b < B; ++b)
    for (int64_t r0 = 0; r0 < H; r0 += rows) {
      const int64_t r1 = std::min(H, r0 + rows);
      for (int u = 0; u < 3; ++u)
        for (int v = 0; v < 3; ++v)
          for (int64_t o0 = 0; o0 < O; o0 += 16 * CB) {
            int64_t c0 = 0;
            for (; c0 + CIB <= C; c0 += CIB)
              wgrad_block<CIB, CB>(xp, dy, dw, H, W, C, O, b, r0, r1, u, v, c0, o0);
            for (; c0 + 1 <= C; c0 += 1)
              wgrad_block<1, CB>(xp, dy, dw, H, W, C, O, b, r0, r1, u, v, c0, o0);
          }
    }
}

template <int CB>
void matmul_tn(const float* x, const float* dy, float* out, int64_t N, int64_t K, int64_t M) {
  std::memset(out, 0, sizeof(float) * K * M);
  constexpr int CIB = 16 / CB > 4 ? 16 / CB : 4;
  constexpr int64_t chunk = 256;  // rows per pass: a chunk of x and dy stays in L1/L2
  for (int64_t p0 = 0; p0 < N; p0 += chunk) {
    const int64_t n = std::min(chunk, N - p0);
    for (int64_t o0 = 0; o0 < M; o0 += 16 * CB) {
      int64_t k0 = 0;
      for (; k0 + CIB <= K; k0 += CIB) {
        v16 acc[CIB][CB];
        acc_load(acc, out + k0 * M + o0, M);
        tn_rows(acc, x + p0 * K + k0, K, dy + p0 * M + o0, M, n);
        acc_store(acc, out + k0 * M + o0, M);
      }
      for (; k0 < K; ++k0) {
        v16 acc[1][CB];
        acc_load(acc, out + k0 * M + o0, M);
        tn_rows(acc, x + p0 * K + k0, K, dy + p0 * M + o0, M, n);
        acc_store(acc, out + k0 * M + o0, M);
      }
    }
  }
}

// Calls f(std::integral_constant<int, CB>{}) with CB = 4, 2 or 1 output vectors per block: the
// widest that divides the M (Cout) output channels, M a multiple of 16.
template <class F>
void with_vector_block(int64_t M, F f) {
  if (M % 64 == 0) f(std::integral_constant<int, 4>{});
  else if (M % 32 == 0) f(std::integral_constant<int, 2>{});
  else f(std::integral_constant<int, 1>{});
}

// Validates the conv input(s) (one NHWC array, or b != nullptr: two concatenated on the channel
// axis) and pads them into the scratch buffer; on success fills B, H, W, C and xp.
ffi::Error prepare(const char* what, Buf* a, Buf* b, int64_t& B, int64_t& H, int64_t& W, int64_t& C,
                   float*& xp) {
  auto ad = a->dimensions();
  if (ad.size() != 4) return ffi::Error::InvalidArgument(std::string(what) + ": expected NHWC input");
  B = ad[0], H = ad[1], W = ad[2];
  const int64_t C1 = ad[3];
  int64_t C2 = 0;
  if (b != nullptr) {
    auto bd = b->dimensions();
    if (bd.size() != 4 || bd[0] != B || bd[1] != H || bd[2] != W)
      return ffi::Error::InvalidArgument(std::string(what) + ": the two inputs differ in (B, H, W)");
    C2 = bd[3];
  }
  C = C1 + C2;
  xp = scratch(static_cast<size_t>(B * (H + 2) * (W + 2) * C));
  if (b == nullptr) pad1(a->typed_data(), B, H, W, C, xp);
  else pad_cat(a->typed_data(), C1, b->typed_data(), C2, B, H, W, xp);
  return ffi::Error::Success();
}

ffi::Error conv_fwd(const char* what, Buf* x1, Buf* x2,
                    Buf& w, Out& y) {
  auto wd = w.dimensions();
  if (wd.size() != 4 || wd[0] != 3 || wd[1] != 3)
    return ffi::Error::InvalidArgument(std::string(what) + ": kernel must be (3, 3, Cin, Cout)");
  const int64_t O = wd[3];
  if (O % 16 != 0) return ffi::Error::InvalidArgument(std::string(what) + ": Cout must be a multiple of 16");
  int64_t B, H, W, C;
  float* xp = nullptr;
  if (auto e = prepare(what, x1, x2, B, H, W, C, xp); e.failure()) return e;
  if (wd[2] != C) return ffi::Error::InvalidArgument(std::string(what) + ": kernel Cin != input channels");
  const float* wp = w.typed_data();
  float* yp = y->typed_data();
  // Output channel blocks of CB vectors, pixel blocks of 16 / CB (16 accumulators).
  with_vector_block(O, [&](auto cb) { fwd<16 / cb.value, cb.value>(xp, wp, yp, B, H, W, C, O); });
  return ffi::Error::Success();
}

ffi::Error conv_wgrad(const char* what, Buf* x1, Buf* x2,
                      Buf& dy, Out& dw) {
  auto dd = dy.dimensions();
  if (dd.size() != 4) return ffi::Error::InvalidArgument(std::string(what) + ": dy must be rank 4");
  const int64_t O = dd[3];
  if (O % 16 != 0) return ffi::Error::InvalidArgument(std::string(what) + ": Cout must be a multiple of 16");
  int64_t B, H, W, C;
  float* xp = nullptr;
  if (auto e = prepare(what, x1, x2, B, H, W, C, xp); e.failure()) return e;
  if (dd[0] != B || dd[1] != H || dd[2] != W)
    return ffi::Error::InvalidArgument(std::string(what) + ": x and dy differ in (B, H, W)");
  const float* dyp = dy.typed_data();
  float* dwp = dw->typed_data();
  with_vector_block(O, [&](auto cb) { wgrad<cb.value>(xp, dyp, dwp, B, H, W, C, O); });
  return ffi::Error::Success();
}

ffi::Error Conv3x3FwdImpl(Buf x, Buf w, Out y) {
  return conv_fwd("sssjax_conv3x3_fwd", &x, nullptr, w, y);
}

ffi::Error Conv3x3Fwd2Impl(Buf x1, Buf x2, Buf w,
                           Out y) {
  return conv_fwd("sssjax_conv3x3_fwd2", &x1, &x2, w, y);
}

ffi::Error Conv3x3WgradImpl(Buf x, Buf dy, Out dw) {
  return conv_wgrad("sssjax_conv3x3_wgrad", &x, nullptr, dy, dw);
}

ffi::Error Conv3x3Wgrad2Impl(Buf x1, Buf x2, Buf dy,
                             Out dw) {
  return conv_wgrad("sssjax_conv3x3_wgrad2", &x1, &x2, dy, dw);
}

ffi::Error MatmulTnImpl(Buf x, Buf dy,
                        Out out) {
  auto xd = x.dimensions();
  auto dd = dy.dimensions();
  if (xd.size() != 2 || dd.size() != 2 || xd[0] != dd[0])
    return ffi::Error::InvalidArgument("sssjax_matmul_tn: expected x (N, K) and dy (N, M)");
  const int64_t N = xd[0], K = xd[1], M = dd[1];
  if (M % 16 != 0) return ffi::Error::InvalidArgument("sssjax_matmul_tn: M must be a multiple of 16");
  with_vector_block(M, [&](auto cb) {
    matmul_tn<cb.value>(x.typed_data(), dy.typed_data(), out->typed_data(), N, K, M);
  });
  return ffi::Error::Success();
}

// 2x2 stride-2 max-pool on NHWC (H and W even); plain loops over the contiguous channel axis,
// which the compiler vectorises.
ffi::Error MaxPool2Impl(Buf x, Out y) {
  auto d = x.dimensions();
  if (d.size() != 4 || d[1] % 2 || d[2] % 2)
    return ffi::Error::InvalidArgument("sssjax_maxpool2: expected (B, H, W, C) with H and W even");
  const int64_t B = d[0], H = d[1], W = d[2], C = d[3], h = H / 2, w = W / 2;
  const float* __restrict__ xp = x.typed_data();
  float* __restrict__ yp = y->typed_data();
  for (int64_t b = 0; b < B; ++b)
    for (int64_t i = 0; i < h; ++i)
      for (int64_t j = 0; j < w; ++j) {
        const float* __restrict__ x00 = xp + ((b * H + 2 * i) * W + 2 * j) * C;
        const float* x01 = x00 + C;
        const float* x10 = x00 + W * C;
        const float* x11 = x10 + C;
        float* out = yp + ((b * h + i) * w + j) * C;
        for (int64_t c = 0; c < C; ++c)
          out[c] = std::max(std::max(x00[c], x01[c]), std::max(x10[c], x11[c]));
      }
  return ffi::Error::Success();
}

ffi::Error MaxPool2BwdImpl(Buf x, Buf y,
                           Buf dy, Out dx) {
  auto d = x.dimensions();
  if (d.size() != 4 || d[1] % 2 || d[2] % 2)
    return ffi::Error::InvalidArgument("sssjax_maxpool2_bwd: expected (B, H, W, C) with H and W even");
  const int64_t B = d[0], H = d[1], W = d[2], C = d[3], h = H / 2, w = W / 2;
  const float* __restrict__ xp = x.typed_data();
  const float* __restrict__ yp = y.typed_data();
  const float* __restrict__ dyp = dy.typed_data();
  float* __restrict__ dxp = dx->typed_data();
  for (int64_t b = 0; b < B; ++b)
    for (int64_t i = 0; i < h; ++i)
      for (int64_t j = 0; j < w; ++j) {
        const int64_t o00 = ((b * H + 2 * i) * W + 2 * j) * C, o01 = o00 + C, o10 = o00 + W * C,
                      o11 = o10 + C;
        const int64_t q = ((b * h + i) * w + j) * C;
        int64_t c = 0;
        for (; c + 16 <= C; c += 16) {
          const v16 m = load(yp + q + c), one = v16{} + 1.0f, zero = v16{};
          const v16 e00 = load(xp + o00 + c) == m ? one : zero;
          const v16 e01 = load(xp + o01 + c) == m ? one : zero;
          const v16 e10 = load(xp + o10 + c) == m ? one : zero;
          const v16 e11 = load(xp + o11 + c) == m ? one : zero;
          const v16 g = load(dyp + q + c) / (e00 + e01 + e10 + e11);
          store(dxp + o00 + c, e00 * g);
          store(dxp + o01 + c, e01 * g);
          store(dxp + o10 + c, e10 * g);
          store(dxp + o11 + c, e11 * g);
        }
        for (; c < C; ++c) {
          const float m = yp[q + c];
          const float e00 = xp[o00 + c] == m, e01 = xp[o01 + c] == m, e10 = xp[o10 + c] == m,
                      e11 = xp[o11 + c] == m;
          const float g = dyp[q + c] / (e00 + e01 + e10 + e11);
          dxp[o00 + c] = e00 * g;
          dxp[o01 + c] = e01 * g;
          dxp[o10 + c] = e10 * g;
          dxp[o11 + c] = e11 * g;
        }
      }
  return ffi::Error::Success();
}

ffi::Error ScaleShiftReluImpl(Buf x, Buf a,
                              Buf sh, Out y) {
  auto d = x.dimensions();
  if (d.size() != 4 || a.element_count() != static_cast<size_t>(d[0] * d[3]) ||
      sh.element_count() != a.element_count())
    return ffi::Error::InvalidArgument("sssjax_scale_shift_relu: expected x (B, H, W, C), a and s (B, C)");
  const int64_t B = d[0], P = d[1] * d[2], C = d[3];
  const float* __restrict__ xp = x.typed_data();
  float* __restrict__ yp = y->typed_data();
  if (C % 16 == 0 && C <= 128) {  // vector path: coefficients held in registers
    const int64_t nv = C / 16;
    const v16 zero = v16{};
    for (int64_t b = 0; b < B; ++b) {
      v16 av[8], sv[8];
      for (int64_t k = 0; k < nv; ++k) {
        av[k] = load(a.typed_data() + b * C + 16 * k);
        sv[k] = load(sh.typed_data() + b * C + 16 * k);
      }
      for (int64_t p = 0; p < P; ++p) {
        const int64_t o = (b * P + p) * C;
        for (int64_t k = 0; k < nv; ++k) {
          const v16 v = load(xp + o + 16 * k) * av[k] + sv[k];
          store(yp + o + 16 * k, v > zero ? v : zero);
        }
      }
    }
    return ffi::Error::Success();
  }
  for (int64_t b = 0; b < B; ++b) {
    const float* __restrict__ ab = a.typed_data() + b * C;
    const float* __restrict__ sb = sh.typed_data() + b * C;
    for (int64_t p = 0; p < P; ++p) {
      const float* __restrict__ xr = xp + (b * P + p) * C;
      float* __restrict__ yr = yp + (b * P + p) * C;
      for (int64_t c = 0; c < C; ++c) yr[c] = std::max(xr[c] * ab[c] + sb[c], 0.0f);
    }
  }
  return ffi::Error::Success();
}

ffi::Error ScaleShiftReluBwdImpl(Buf x, Buf y,
                                 Buf dy, Buf a,
                                 Out dx, Out da,
                                 Out ds) {
  auto d = x.dimensions();
  if (d.size() != 4 || a.element_count() != static_cast<size_t>(d[0] * d[3]))
    return ffi::Error::InvalidArgument("sssjax_scale_shift_relu_bwd: expected x (B, H, W, C) and a (B, C)");
  const int64_t B = d[0], P = d[1] * d[2], C = d[3];
  const float* __restrict__ xp = x.typed_data();
  const float* __restrict__ yp = y.typed_data();
  const float* __restrict__ gp = dy.typed_data();
  float* __restrict__ dxp = dx->typed_data();
  if (C % 16 == 0 && C <= 128) {  // vector path: per-channel sums held in registers
    const int64_t nv = C / 16;
    const v16 zero = v16{};
    for (int64_t b = 0; b < B; ++b) {
      v16 sa[8], ss[8], av[8];
      for (int64_t k = 0; k < nv; ++k) {
        sa[k] = zero;
        ss[k] = zero;
        av[k] = load(a.typed_data() + b * C + 16 * k);
      }
      for (int64_t p = 0; p < P; ++p) {
        const int64_t o = (b * P + p) * C;
        for (int64_t k = 0; k < nv; ++k) {
          const v16 yv = load(yp + o + 16 * k);
          const v16 g = yv > zero ? load(gp + o + 16 * k) : zero;
          store(dxp + o + 16 * k, g * av[k]);
          sa[k] += g * load(xp + o + 16 * k);
          ss[k] += g;
        }
      }
      for (int64_t k = 0; k < nv; ++k) {
        store(da->typed_data() + b * C + 16 * k, sa[k]);
        store(ds->typed_data() + b * C + 16 * k, ss[k]);
      }
    }
    return ffi::Error::Success();
  }
  std::vector<float> sa(C), ss(C);
  for (int64_t b = 0; b < B; ++b) {
    const float* __restrict__ ab = a.typed_data() + b * C;
    float* __restrict__ sap = sa.data();
    float* __restrict__ ssp = ss.data();
    std::fill(sa.begin(), sa.end(), 0.0f);
    std::fill(ss.begin(), ss.end(), 0.0f);
    for (int64_t p = 0; p < P; ++p) {
      const int64_t o = (b * P + p) * C;
      for (int64_t c = 0; c < C; ++c) {
        const float g = yp[o + c] > 0.0f ? gp[o + c] : 0.0f;
        dxp[o + c] = g * ab[c];
        sap[c] += g * xp[o + c];
        ssp[c] += g;
      }
    }
    std::memcpy(da->typed_data() + b * C, sa.data(), sizeof(float) * C);
    std::memcpy(ds->typed_data() + b * C, ss.data(), sizeof(float) * C);
  }
  return ffi::Error::Success();
}

// For output index I of a 2x upsampling of n samples: the nearer source i and the other one.
inline void up_src(int64_t I, int64_t n, int64_t& i, int64_t& i2) {
  i = I / 2;
  i2 = std::min<int64_t>(std::max<int64_t>(i + ((I & 1) ? 1 : -1), 0), n - 1);
}

ffi::Error Upsample2Impl(Buf x, Out y) {
  auto d = x.dimensions();
  if (d.size() != 4) return ffi::Error::InvalidArgument("sssjax_upsample2: expected (B, h, w, C)");
  const int64_t B = d[0], h = d[1], w = d[2], C = d[3], H = 2 * h, W = 2 * w;
  const float* __restrict__ xp = x.typed_data();
  float* __restrict__ yp = y->typed_data();
  for (int64_t b = 0; b < B; ++b)
    for (int64_t I = 0; I < H; ++I) {
      int64_t i, i2;
      up_src(I, h, i, i2);
      for (int64_t J = 0; J < W; ++J) {
        int64_t j, j2;
        up_src(J, w, j, j2);
        const float* __restrict__ p00 = xp + ((b * h + i) * w + j) * C;
        const float* __restrict__ p10 = xp + ((b * h + i2) * w + j) * C;
        const float* __restrict__ p01 = xp + ((b * h + i) * w + j2) * C;
        const float* __restrict__ p11 = xp + ((b * h + i2) * w + j2) * C;
        float* __restrict__ out = yp + ((b * H + I) * W + J) * C;
        for (int64_t c = 0; c < C; ++c)
          out[c] = 0.5625f * p00[c] + 0.1875f * p10[c] + 0.1875f * p01[c] + 0.0625f * p11[c];
      }
    }
  return ffi::Error::Success();
}

ffi::Error Upsample2BwdImpl(Buf dy, Out dx) {
  auto d = dx->dimensions();
  auto e = dy.dimensions();
  if (d.size() != 4 || e.size() != 4 || e[1] != 2 * d[1] || e[2] != 2 * d[2])
    return ffi::Error::InvalidArgument("sssjax_upsample2_bwd: expected dy (B, 2h, 2w, C) for dx (B, h, w, C)");
  const int64_t B = d[0], h = d[1], w = d[2], C = d[3], H = 2 * h, W = 2 * w;
  const float* __restrict__ gp = dy.typed_data();
  float* xp = dx->typed_data();
  std::memset(xp, 0, sizeof(float) * B * h * w * C);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t I = 0; I < H; ++I) {
      int64_t i, i2;
      up_src(I, h, i, i2);
      for (int64_t J = 0; J < W; ++J) {
        int64_t j, j2;
        up_src(J, w, j, j2);
        const float* __restrict__ g = gp + ((b * H + I) * W + J) * C;
        // The four targets coincide at clamped edges: one loop per target keeps the sums right.
        float* p = xp + ((b * h + i) * w + j) * C;
        for (int64_t c = 0; c < C; ++c) p[c] += 0.5625f * g[c];
        p = xp + ((b * h + i2) * w + j) * C;
        for (int64_t c = 0; c < C; ++c) p[c] += 0.1875f * g[c];
        p = xp + ((b * h + i) * w + j2) * C;
        for (int64_t c = 0; c < C; ++c) p[c] += 0.1875f * g[c];
        p = xp + ((b * h + i2) * w + j2) * C;
        for (int64_t c = 0; c < C; ++c) p[c] += 0.0625f * g[c];
      }
    }
  return ffi::Error::Success();
}


// The per-pixel solve of sssjax.gather._solve_block, 16 pixels of one channel per vector.
constexpr int kMaxTerms = 32;

ffi::Error PackedSolveImpl(Buf normal, Buf rhs, Buf coeffs, Buf mask, float gain_damping,
                           float shape_damping, int32_t shapes, Out out) {
  auto qd = rhs.dimensions();
  if (qd.size() != 3) return ffi::Error::InvalidArgument("sssjax_packed_solve: expected rhs (C, R, n)");
  const int64_t C = qd[0], R = qd[1], n = qd[2], P = R * (R + 1) / 2;
  auto nd = normal.dimensions();
  if (R > kMaxTerms || nd.size() != 3 || nd[0] != C || nd[1] != P || nd[2] != n ||
      coeffs.element_count() != static_cast<size_t>(n * R * C) || mask.element_count() != static_cast<size_t>(n))
    return ffi::Error::InvalidArgument(
        "sssjax_packed_solve: expected normal (C, R(R+1)/2, n), rhs (C, R, n), coeffs (n, R, C), mask (n), R <= 32");
  const float* __restrict__ Np = normal.typed_data();
  const float* __restrict__ qp = rhs.typed_data();
  const float* __restrict__ ap = coeffs.typed_data();
  const float* __restrict__ mp = mask.typed_data();
  float* __restrict__ op = out->typed_data();
  const float tiny = 1.17549435e-38f;  // float32's smallest normal, as jnp.finfo(float32).tiny
  int pos[kMaxTerms][kMaxTerms];  // packed index of (i, j), either order
  for (int i = 0, t = 0; i < R; ++i)
    for (int j = i; j < R; ++j, ++t) pos[i][j] = pos[j][i] = t;
  std::vector<v16> Mv(P), Uv(P);
  v16 a[kMaxTerms], q[kMaxTerms], na[kMaxTerms], b[kMaxTerms], y[kMaxTerms];
  alignas(64) float tmp[16];
  for (int64_t j0 = 0; j0 < n; j0 += 16) {
    const int lanes = static_cast<int>(std::min<int64_t>(16, n - j0));
    for (int64_t c = 0; c < C; ++c) {
      for (int t = 0; t < P; ++t) {
        const float* src = Np + (c * P + t) * n + j0;
        if (lanes == 16) Mv[t] = load(src);
        else {
          for (int l = 0; l < 16; ++l) tmp[l] = l < lanes ? src[l] : 0.0f;
          Mv[t] = load(tmp);
        }
      }
      for (int r = 0; r < R; ++r) {
        const float* src = qp + (c * R + r) * n + j0;
        for (int l = 0; l < 16; ++l) tmp[l] = l < lanes ? src[l] : 0.0f;
        q[r] = load(tmp);
        for (int l = 0; l < 16; ++l) tmp[l] = l < lanes ? ap[((j0 + l) * R + r) * C + c] : 0.0f;
        a[r] = load(tmp);
      }
      v16 ana = v16{}, aq = v16{}, diag = v16{};
      for (int r = 0; r < R; ++r) {
        v16 acc = v16{};
        for (int s2 = 0; s2 < R; ++s2) acc += Mv[pos[r][s2]] * a[s2];
        na[r] = acc;
        ana += a[r] * acc;
        aq += a[r] * q[r];
        diag += Mv[pos[r][r]];
      }
      v16 g = 1.0f + (aq - ana) / ((1.0f + gain_damping) * ana + tiny);
      g = g < 0.0f ? v16{} : g;
      g = g > 4.0f ? v16{} + 4.0f : g;
      for (int r = 0; r < R; ++r) b[r] = g * a[r];
      if (shapes) {
        const v16 lam = shape_damping * (diag / static_cast<float>(R)) + tiny;
        // N + lam I = U^T U, U upper triangular, packed as N
        for (int i = 0; i < R; ++i) {
          v16 d = Mv[pos[i][i]] + lam;
          for (int k = 0; k < i; ++k) d -= Uv[pos[k][i]] * Uv[pos[k][i]];
          store(tmp, d);
          for (int l = 0; l < 16; ++l) tmp[l] = std::sqrt(tmp[l]);
          const v16 u = load(tmp), inv = 1.0f / u;
          Uv[pos[i][i]] = u;
          for (int j = i + 1; j < R; ++j) {
            v16 e = Mv[pos[i][j]];
            for (int k = 0; k < i; ++k) e -= Uv[pos[k][i]] * Uv[pos[k][j]];
            Uv[pos[i][j]] = e * inv;
          }
        }
        for (int i = 0; i < R; ++i) {  // U^T y = q - g N a
          v16 e = q[i] - g * na[i];
          for (int k = 0; k < i; ++k) e -= Uv[pos[k][i]] * y[k];
          y[i] = e / Uv[pos[i][i]];
        }
        for (int i = R - 1; i >= 0; --i) {  // U x = y
          v16 e = y[i];
          for (int j = i + 1; j < R; ++j) e -= Uv[pos[i][j]] * y[j];
          y[i] = e / Uv[pos[i][i]];
          b[i] += y[i];
        }
      }
      for (int r = 0; r < R; ++r) {
        store(tmp, b[r]);
        for (int l = 0; l < lanes; ++l) {
          const int64_t o = ((j0 + l) * R + r) * C + c;
          op[o] = mp[j0 + l] != 0.0f ? tmp[l] : ap[o];
        }
      }
    }
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxUpsample2, Upsample2Impl,
                              ffi::Ffi::Bind().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxUpsample2Bwd, Upsample2BwdImpl,
                              ffi::Ffi::Bind().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxScaleShiftRelu, ScaleShiftReluImpl,
                              ffi::Ffi::Bind().Arg<Buf>().Arg<Buf>().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxScaleShiftReluBwd, ScaleShiftReluBwdImpl,
                              ffi::Ffi::Bind().Arg<Buf>().Arg<Buf>().Arg<Buf>().Arg<Buf>()
                                  .Ret<Buf>().Ret<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxMaxPool2, MaxPool2Impl,
                              ffi::Ffi::Bind().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxMaxPool2Bwd, MaxPool2BwdImpl,
                              ffi::Ffi::Bind().Arg<Buf>().Arg<Buf>().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxMatmulTn, MatmulTnImpl,
                              ffi::Ffi::Bind().Arg<Buf>().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxConv3x3Fwd, Conv3x3FwdImpl,
                              ffi::Ffi::Bind().Arg<Buf>().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxConv3x3Fwd2, Conv3x3Fwd2Impl,
                              ffi::Ffi::Bind().Arg<Buf>().Arg<Buf>().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxConv3x3Wgrad2, Conv3x3Wgrad2Impl,
                              ffi::Ffi::Bind().Arg<Buf>().Arg<Buf>().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxConv3x3Wgrad, Conv3x3WgradImpl,
                              ffi::Ffi::Bind().Arg<Buf>().Arg<Buf>().Ret<Buf>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SssjaxPackedSolve, PackedSolveImpl,
                              ffi::Ffi::Bind()
                                  .Arg<Buf>()
                                  .Arg<Buf>()
                                  .Arg<Buf>()
                                  .Arg<Buf>()
                                  .Attr<float>("gain_damping")
                                  .Attr<float>("shape_damping")
                                  .Attr<int32_t>("shapes")
                                  .Ret<Buf>());
