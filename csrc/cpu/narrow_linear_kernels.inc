// The CPU kernels of grt::narrow_linear(_backward), included once per instruction set by
// narrow_linear.cpp (inside namespace grt::<isa>, under a matching "#pragma GCC target"), so the
// channel loops are vectorised for SSE2, AVX2 and AVX-512 from one source.  The arithmetic is
// the same scalar sequence per element in every copy (no FMA contraction: -ffp-contract=off,
// sums in the same order), so every copy gives the same bits.
// No include guard: meant to be included several times.

// y[r, :] = bias + sum_d x[r, d] * wt[d, :] over rows [0, M), wt = weight.t() (D, C).
template <typename T>
void linear_forward(const T* __restrict x, const T* __restrict wt, const T* __restrict bias, T* __restrict y,
                    int64_t M, int64_t D, int64_t C) {
  at::parallel_for(0, M, std::max<int64_t>(1, 16384 / std::max<int64_t>(1, C)), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      T* __restrict yr = y + r * C;
      const T* __restrict xr = x + r * D;
      if (bias != nullptr) {
        for (int64_t c = 0; c < C; ++c) yr[c] = bias[c];
      } else {
        for (int64_t c = 0; c < C; ++c) yr[c] = T(0);
      }
      for (int64_t d = 0; d < D; ++d) {
        const T xd = xr[d];
        const T* __restrict wd = wt + d * C;
        for (int64_t c = 0; c < C; ++c) yr[c] += xd * wd[c];
      }
    }
  });
}

// Rows [r0, r1): part[d * C + c] += sum_r grad[r, c] * x[r, d] (d < D) and part[D * C + c] +=
// sum_r grad[r, c] (with_bias), in blocks of kBlock rows summed in T and added into the double
// part; gx[r, d] = sum_c grad[r, c] * weight[c, d] where gx is given.
template <typename T>
void linear_backward_rows(const T* __restrict g, const T* __restrict x, const T* __restrict w, double* __restrict part,
                          T* __restrict gx, int64_t r0, int64_t r1, int64_t D, int64_t C, bool with_bias,
                          T* __restrict blk) {
  constexpr int64_t kBlock = 128;
  const int64_t width = (D + (with_bias ? 1 : 0)) * C;
  for (int64_t b0 = r0; b0 < r1; b0 += kBlock) {
    const int64_t b1 = std::min(b0 + kBlock, r1);
    for (int64_t i = 0; i < width; ++i) blk[i] = T(0);
    for (int64_t r = b0; r < b1; ++r) {
      const T* __restrict gr = g + r * C;
      const T* __restrict xr = x + r * D;
      for (int64_t d = 0; d < D; ++d) {
        const T xd = xr[d];
        T* __restrict bd = blk + d * C;
        for (int64_t c = 0; c < C; ++c) bd[c] += gr[c] * xd;
      }
      if (with_bias) {
        T* __restrict bb = blk + D * C;
        for (int64_t c = 0; c < C; ++c) bb[c] += gr[c];
      }
      if (gx != nullptr) {
        for (int64_t d = 0; d < D; ++d) {
          T s = T(0);
          for (int64_t c = 0; c < C; ++c) s += gr[c] * w[c * D + d];
          gx[r * D + d] = s;
        }
      }
    }
    for (int64_t i = 0; i < width; ++i) part[i] += static_cast<double>(blk[i]);
  }
}

// The backward over rows [0, M) in P fixed chunks (P = the thread count, at most one per 1024
// rows), each summing into its own double buffer; the buffers are added in chunk order, so the
// result is bit-identical run to run for a fixed thread count.
template <typename T>
void linear_backward(const T* g, const T* x, const T* w, T* gw, T* gb, T* gx, int64_t M, int64_t D, int64_t C) {
  const bool with_bias = gb != nullptr;
  const int64_t width = (D + (with_bias ? 1 : 0)) * C;
  const int64_t P = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (M + 1023) / 1024));
  std::vector<double> parts(static_cast<size_t>(P * width), 0.0);
  at::parallel_for(0, P, 1, [&](int64_t b, int64_t e) {
    std::vector<T> blk(static_cast<size_t>(width));
    for (int64_t t = b; t < e; ++t) {
      linear_backward_rows<T>(g, x, w, parts.data() + t * width, gx, t * M / P, (t + 1) * M / P, D, C, with_bias,
                              blk.data());
    }
  });
  for (int64_t t = 1; t < P; ++t) {
    for (int64_t i = 0; i < width; ++i) parts[i] += parts[t * width + i];
  }
  for (int64_t c = 0; c < C; ++c) {
    for (int64_t d = 0; d < D; ++d) gw[c * D + d] = static_cast<T>(parts[d * C + c]);
    if (with_bias) gb[c] = static_cast<T>(parts[D * C + c]);
  }
}
