// The CPU attention kernels, included once per instruction set by attention.cpp
// (inside namespace grt::<isa>, under a matching "#pragma GCC target"), so the
// channel loops are vectorised for SSE2, AVX2 and AVX-512 from one source.  The
// arithmetic is the same scalar IEEE sequence per (n, j, c) in every copy (no
// FMA contraction: -ffp-contract=off; sums over neighbours in the same order),
// so all copies give bit-identical results; tests/test_attention.py checks it.
// No include guard: meant to be included several times.

// ----------------------------------------------------------------- forward

// Returns whether some idx entry was outside [-1, M) (skipped like -1).
template <typename T, bool SOFTMAX, bool PIV>
bool forward_rows(const T* __restrict q, const T* __restrict k, const T* __restrict v, const T* __restrict pe,
                  const int64_t* __restrict idx, T* __restrict out, T* __restrict lse, int64_t N, int64_t M,
                  int64_t K, int64_t C, const RowStrides& ld) {
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, K * C));
  std::atomic<bool> bad_index{false};
  at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
    std::vector<T> acc_buf(C), mx_buf(C), s_buf(C);
    T* __restrict acc = acc_buf.data();
    T* __restrict mx = mx_buf.data();
    T* __restrict s = s_buf.data();
    bool bad = false;
    for (int64_t n = begin; n < end; ++n) {
      const T* __restrict qn = q + n * ld.q;
      const int64_t* __restrict in = idx + n * K;
      std::fill(acc, acc + C, T(0));
      if (SOFTMAX) {
        std::fill(mx, mx + C, -std::numeric_limits<T>::infinity());
        std::fill(s, s + C, T(0));
        for (int64_t j = 0; j < K; ++j) {  // pass 1: per-channel max of z
          const int64_t m = in[j];
          if (!valid_index(m, M)) continue;
          const T* __restrict km = k + m * ld.k;
          const T* __restrict pj = pe + (n * K + j) * C;
          for (int64_t c = 0; c < C; ++c) {
            const T z = pair_z(qn[c], km[c], pj[c]);
            mx[c] = z > mx[c] ? z : mx[c];
          }
        }
      }
      for (int64_t j = 0; j < K; ++j) {
        const int64_t m = in[j];
        if (!valid_index(m, M)) {
          bad |= m != -1;
          continue;
        }
        const T* __restrict km = k + m * ld.k;
        const T* __restrict vm = v + m * ld.v;
        const T* __restrict pj = pe + (n * K + j) * C;
        if (SOFTMAX) {
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) {
            const T e = gexp(pair_z(qn[c], km[c], pj[c]) - mx[c]);
            s[c] += e;
            acc[c] += e * pair_value<T, PIV>(vm[c], pj[c]);
          }
        } else {
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) {
            acc[c] += gaussian_weight(pair_z(qn[c], km[c], pj[c])) * pair_value<T, PIV>(vm[c], pj[c]);
          }
        }
      }
      T* __restrict on = out + n * C;
      if (SOFTMAX) {
        T* __restrict ln = lse + n * C;
        for (int64_t c = 0; c < C; ++c) {
          softmax_finish(mx[c], s[c], acc[c], ln[c]);
          on[c] = acc[c];
        }
      } else {
        std::copy(acc, acc + C, on);
      }
    }
    if (bad) bad_index.store(true, std::memory_order_relaxed);
  });
  return bad_index.load();
}

// ----------------------------------------------------------------- backward

// Rows [n0, n1): grad_q, grad_pe; with SCATTER also adds into bk/bv
// (grad_k/grad_v partial sums owned by the caller's chunk alone).
template <typename T, bool SOFTMAX, bool PIV, bool SCATTER>
void backward_rows(const T* __restrict go, const T* __restrict q, const T* __restrict k, const T* __restrict v,
                   const T* __restrict pe, const int64_t* __restrict idx, const T* __restrict out,
                   const T* __restrict lse, T* __restrict gq, T* __restrict gpe, T* __restrict bk,
                   T* __restrict bv, int64_t n0, int64_t n1, int64_t M, int64_t K, int64_t C, const RowStrides& ld,
                   T* __restrict acc) {
  for (int64_t n = n0; n < n1; ++n) {
    const T* __restrict qn = q + n * ld.q;
    const T* __restrict gn = go + n * C;
    const T* __restrict on = SOFTMAX ? out + n * C : nullptr;
    const T* __restrict ln = SOFTMAX ? lse + n * C : nullptr;
    const int64_t* __restrict in = idx + n * K;
    std::fill(acc, acc + C, T(0));
    for (int64_t j = 0; j < K; ++j) {
      const int64_t m = in[j];
      T* __restrict gp = gpe + (n * K + j) * C;
      if (!valid_index(m, M)) {
        std::fill(gp, gp + C, T(0));
        continue;
      }
      const T* __restrict km = k + m * ld.k;
      const T* __restrict vm = v + m * ld.v;
      const T* __restrict pj = pe + (n * K + j) * C;
      T* __restrict bkm = SCATTER ? bk + m * C : nullptr;
      T* __restrict bvm = SCATTER ? bv + m * C : nullptr;
#pragma omp simd
      for (int64_t c = 0; c < C; ++c) {
        T dz, ga;
        pair_grad<T, SOFTMAX, PIV>(qn[c], km[c], vm[c], pj[c], gn[c], SOFTMAX ? on[c] : T(0),
                                    SOFTMAX ? ln[c] : T(0), dz, ga);
        acc[c] += dz;
        gp[c] = PIV ? dz + ga : dz;
        if (SCATTER) {
          bkm[c] -= dz;
          bvm[c] += ga;
        }
      }
    }
    std::copy(acc, acc + C, gq + n * C);
  }
}

// Backward.  Rows are split into P fixed chunks (P = thread count); chunk t
// scatters grad_k/grad_v into its own buffer (chunk 0 into the outputs),
// and the buffers are summed in chunk order: no atomics, bit-identical run
// to run.  Where the P-1 extra buffers would exceed kMaxScratch bytes, a
// second pass over key rows through a reverse-neighbour CSR recomputes each
// pair's grads instead (bit-identical for any thread count).
// kMaxScratch: 256 MiB, or the environment variable GRT_ATTENTION_CPU_SCRATCH
// (bytes; 0 forces the CSR pass, which the tests use).

template <typename T, bool SOFTMAX, bool PIV>
void backward_impl(const T* __restrict go, const T* __restrict q, const T* __restrict k, const T* __restrict v,
                   const T* __restrict pe, const int64_t* __restrict idx, const T* __restrict out,
                   const T* __restrict lse, T* __restrict gq, T* __restrict gk, T* __restrict gv,
                   T* __restrict gpe, int64_t N, int64_t M, int64_t K, int64_t C, const RowStrides& ld) {
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, K * C));
  const int64_t P = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (N + grain - 1) / grain));
  const int64_t limit = max_scratch();
  if (limit > 0 && (P - 1) * 2 * M * C * static_cast<int64_t>(sizeof(T)) <= limit) {
    std::vector<T> extra(static_cast<size_t>((P - 1) * 2 * M * C), T(0));
    at::parallel_for(0, P, 1, [&](int64_t b, int64_t e) {
      std::vector<T> acc(C);
      for (int64_t t = b; t < e; ++t) {
        T* bk = t == 0 ? gk : extra.data() + (t - 1) * 2 * M * C;
        T* bv = t == 0 ? gv : bk + M * C;
        backward_rows<T, SOFTMAX, PIV, true>(go, q, k, v, pe, idx, out, lse, gq, gpe, bk, bv, t * N / P,
                                             (t + 1) * N / P, M, K, C, ld, acc.data());
      }
    });
    if (P > 1) {
      at::parallel_for(0, M, std::max<int64_t>(1, 16384 / std::max<int64_t>(1, C)), [&](int64_t b, int64_t e) {
        for (int64_t t = 1; t < P; ++t) {
          const T* __restrict bk = extra.data() + (t - 1) * 2 * M * C;
          const T* __restrict bv = bk + M * C;
          for (int64_t i = b * C; i < e * C; ++i) {
            gk[i] += bk[i];
            gv[i] += bv[i];
          }
        }
      });
    }
    return;
  }
  at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
    std::vector<T> acc(C);
    backward_rows<T, SOFTMAX, PIV, false>(go, q, k, v, pe, idx, out, lse, gq, gpe, nullptr, nullptr, begin, end, M, K,
                                          C, ld, acc.data());
  });

  // reverse-neighbour CSR: key m -> pairs p = n*K + j in increasing order
  std::vector<int64_t> rowptr(M + 1, 0);
  const int64_t NK = N * K;
  for (int64_t p = 0; p < NK; ++p) {
    const int64_t m = idx[p];
    if (valid_index(m, M)) ++rowptr[m + 1];
  }
  for (int64_t m = 0; m < M; ++m) rowptr[m + 1] += rowptr[m];
  std::vector<int64_t> pairs(rowptr[M]);
  {
    std::vector<int64_t> fill(rowptr.begin(), rowptr.end() - 1);
    for (int64_t p = 0; p < NK; ++p) {
      const int64_t m = idx[p];
      if (valid_index(m, M)) pairs[fill[m]++] = p;
    }
  }

  // pass 2: keys -> grad_k, grad_v
  const int64_t kgrain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, C * std::max<int64_t>(1, K)));
  at::parallel_for(0, M, kgrain, [&](int64_t begin, int64_t end) {
    for (int64_t m = begin; m < end; ++m) {
      T* __restrict gkm = gk + m * C;
      T* __restrict gvm = gv + m * C;
      std::fill(gkm, gkm + C, T(0));
      std::fill(gvm, gvm + C, T(0));
      const T* __restrict km = k + m * ld.k;
      const T* __restrict vm = v + m * ld.v;
      for (int64_t r = rowptr[m]; r < rowptr[m + 1]; ++r) {
        const int64_t p = pairs[r];
        const int64_t n = p / K;
        const T* __restrict qn = q + n * ld.q;
        const T* __restrict gn = go + n * C;
        const T* __restrict on = SOFTMAX ? out + n * C : nullptr;
        const T* __restrict ln = SOFTMAX ? lse + n * C : nullptr;
        const T* __restrict pj = pe + p * C;
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) {
          T dz, ga;
          pair_grad<T, SOFTMAX, PIV>(qn[c], km[c], vm[c], pj[c], gn[c], SOFTMAX ? on[c] : T(0),
                                      SOFTMAX ? ln[c] : T(0), dz, ga);
          gkm[c] -= dz;
          gvm[c] += ga;
        }
      }
    }
  });
}

// Entry points of this instruction set (dtype and mode already resolved by the caller).
template <typename T>
bool forward(bool softmax, bool piv, const T* q, const T* k, const T* v, const T* pe, const int64_t* idx, T* out,
             T* lse, int64_t N, int64_t M, int64_t K, int64_t C, const RowStrides& ld) {
  bool bad = false;
  with_flags(softmax, piv, [&](auto sm, auto pv) {
    bad = forward_rows<T, decltype(sm)::value, decltype(pv)::value>(q, k, v, pe, idx, out, lse, N, M, K, C, ld);
  });
  return bad;
}

template <typename T>
void backward(bool softmax, bool piv, const T* go, const T* q, const T* k, const T* v, const T* pe,
              const int64_t* idx, const T* out, const T* lse, T* gq, T* gk, T* gv, T* gpe, int64_t N, int64_t M,
              int64_t K, int64_t C, const RowStrides& ld) {
  with_flags(softmax, piv, [&](auto sm, auto pv) {
    backward_impl<T, decltype(sm)::value, decltype(pv)::value>(go, q, k, v, pe, idx, out, lse, gq, gk, gv, gpe, N, M,
                                                               K, C, ld);
  });
}
