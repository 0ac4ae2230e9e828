// The CPU kernels of segment_softmax(_backward), included once per instruction set by
// csrc/cpu/segment.cpp (inside a namespace isa_<name>); the formula is stated there.

constexpr int64_t kChunk = 16;  // channels per CPU task (one AVX-512 vector of float)
// Sums over a cloud's entries are blocked: kBlock entries into a partial, the partials into the
// total.  A float32 sum of n terms in one running total has a rounding error growing like n (a
// 20,000-point cloud with 9 entries per point: 2e-4 relative); blocked, like kBlock + n / kBlock
// (about 1e-6 there), which is what the CUDA kernels' per-block partials reach too.
constexpr int64_t kBlock = 256;

template <typename scalar_t, typename acc_t>
void forward(const scalar_t* x, const bool* mask, const int64_t* off, acc_t* w, int64_t B, int64_t N, int64_t K,
             int64_t C, bool mean_one) {
  const int64_t chunks = (C + kChunk - 1) / kChunk;
  at::parallel_for(0, B * chunks, 1, [&](int64_t t0, int64_t t1) {
    acc_t m[kChunk], s[kChunk], p[kChunk];
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t b = t / chunks, c0 = (t % chunks) * kChunk, cw = std::min(kChunk, C - c0);
      int64_t start, end;
      segment(off, b, N, start, end);
      const int64_t e0 = start * K, e1 = end * K;
      for (int64_t c = 0; c < cw; ++c) {
        m[c] = std::numeric_limits<acc_t>::lowest();
        s[c] = acc_t(0);
      }
      int64_t n = 0;
      for (int64_t e = e0; e < e1; ++e) {
        if (mask && !mask[e]) continue;
        ++n;
        const scalar_t* xe = x + e * C + c0;
        for (int64_t c = 0; c < cw; ++c) {
          const acc_t v = static_cast<acc_t>(xe[c]);
          m[c] = v > m[c] ? v : m[c];  // NaN never becomes the maximum; its exp makes S NaN below
        }
      }
      for (int64_t b0 = e0; b0 < e1; b0 += kBlock) {
        for (int64_t c = 0; c < cw; ++c) p[c] = acc_t(0);
        for (int64_t e = b0, b1 = std::min(b0 + kBlock, e1); e < b1; ++e) {
          if (mask && !mask[e]) continue;
          const scalar_t* xe = x + e * C + c0;
          acc_t* we = w + e * C + c0;  // the exp kept in the output, scaled in the last pass
          for (int64_t c = 0; c < cw; ++c) {
            const acc_t ex = gexp_nonpos(static_cast<acc_t>(xe[c]) - m[c]);  // x <= m, or NaN
            we[c] = ex;
            p[c] += ex;
          }
        }
        for (int64_t c = 0; c < cw; ++c) s[c] += p[c];
      }
      for (int64_t c = 0; c < cw; ++c) {
        const acc_t sum = s[c] < std::numeric_limits<acc_t>::min() ? std::numeric_limits<acc_t>::min() : s[c];
        s[c] = mean_one ? static_cast<acc_t>(n) / sum : sum;  // s is now the factor (mean_one) or the divisor
      }
      for (int64_t e = e0; e < e1; ++e) {
        acc_t* we = w + e * C + c0;
        if (mask && !mask[e]) {  // a masked entry: 0 (NaN where the cloud's sum is, like the others)
          for (int64_t c = 0; c < cw; ++c) we[c] = mean_one ? acc_t(0) * s[c] : acc_t(0) / s[c];
          continue;
        }
        for (int64_t c = 0; c < cw; ++c) we[c] = mean_one ? we[c] * s[c] : we[c] / s[c];
      }
    }
  });
}

template <typename acc_t>
void backward(const acc_t* g, const acc_t* w, const bool* mask, const int64_t* off, acc_t* gx, int64_t B, int64_t N,
              int64_t K, int64_t C, bool mean_one) {
  const int64_t chunks = (C + kChunk - 1) / kChunk;
  at::parallel_for(0, B * chunks, 1, [&](int64_t t0, int64_t t1) {
    acc_t dot[kChunk], p[kChunk];
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t b = t / chunks, c0 = (t % chunks) * kChunk, cw = std::min(kChunk, C - c0);
      int64_t start, end;
      segment(off, b, N, start, end);
      const int64_t e0 = start * K, e1 = end * K;
      for (int64_t c = 0; c < cw; ++c) dot[c] = acc_t(0);
      int64_t n = 0;
      for (int64_t b0 = e0; b0 < e1; b0 += kBlock) {
        for (int64_t c = 0; c < cw; ++c) p[c] = acc_t(0);
        for (int64_t e = b0, b1 = std::min(b0 + kBlock, e1); e < b1; ++e) {
          if (mask && !mask[e]) continue;
          ++n;
          const acc_t *ge = g + e * C + c0, *we = w + e * C + c0;
          for (int64_t c = 0; c < cw; ++c) p[c] += ge[c] * we[c];
        }
        for (int64_t c = 0; c < cw; ++c) dot[c] += p[c];
      }
      const acc_t scale = mean_one ? static_cast<acc_t>(n) : acc_t(1);
      for (int64_t c = 0; c < cw; ++c) dot[c] = n > 0 ? dot[c] / scale : acc_t(0);
      for (int64_t e = e0; e < e1; ++e) {
        const acc_t *ge = g + e * C + c0, *we = w + e * C + c0;
        acc_t* gxe = gx + e * C + c0;
        const bool valid = !mask || mask[e];
        for (int64_t c = 0; c < cw; ++c) gxe[c] = valid ? we[c] * (ge[c] - dot[c]) : acc_t(0);
      }
    }
  });
}
