// The CPU attention kernels, included once per instruction set by attention.cpp
// (inside namespace grt::<isa>, under a matching "#pragma GCC target"), so the
// channel loops are vectorised for SSE2, AVX2 and AVX-512 from one source.  The
// arithmetic is the same scalar IEEE sequence per (n, j, c) in every copy (no
// implicit FMA contraction: -ffp-contract=off; sums over neighbours in the same
// order).  The AVX2 and AVX-512 copies (kFma) fuse the multiply-adds of the exp
// polynomial and of the forward's sum explicitly (madd, attention_math.h), which
// IEEE defines exactly, so those two give bit-identical results; the baseline
// copy, without an FMA unit, rounds each product and differs from them by
// rounding.  tests/test_attention.py checks both.
// T is the storage type of the tensors, acc_t<T> (float for float16/bfloat16)
// the type every value is computed and summed in; outputs are rounded to T
// once, at the end.
// No include guard: meant to be included several times.

// GRT_ISA_FMA: set by csrc/cpu/isa_copies.inc for the copy being compiled.
constexpr bool kFma = GRT_ISA_FMA;

// ----------------------------------------------------------------- forward

// Returns whether some idx entry was outside [-1, M) (skipped like -1).
template <typename T, bool SOFTMAX, bool PIV>
bool forward_rows(const T* __restrict q, const T* __restrict k, const T* __restrict v, const T* __restrict pe,
                  const int64_t* __restrict idx, T* __restrict out, acc_t<T>* __restrict lse, int64_t N, int64_t M,
                  int64_t K, int64_t C, const RowStrides& ld) {
  using A = acc_t<T>;
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, K * C));
  std::atomic<bool> bad_index{false};
  at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
    std::vector<A> acc_buf(C), mx_buf(C), s_buf(C);
    A* __restrict acc = acc_buf.data();
    A* __restrict mx = mx_buf.data();
    A* __restrict s = s_buf.data();
    bool bad = false;
    for (int64_t n = begin; n < end; ++n) {
      const T* __restrict qn = q + n * ld.q;
      const int64_t* __restrict in = idx + n * K;
      std::fill(acc, acc + C, A(0));
      if (SOFTMAX) {
        std::fill(mx, mx + C, -std::numeric_limits<A>::infinity());
        std::fill(s, s + C, A(0));
        for (int64_t j = 0; j < K; ++j) {  // pass 1: per-channel max of z
          const int64_t m = in[j];
          if (!valid_index(m, M)) continue;
          const T* __restrict km = k + m * ld.k;
          const T* __restrict pj = pe + (n * K + j) * C;
          for (int64_t c = 0; c < C; ++c) {
            const A z = pair_z(up(qn[c]), up(km[c]), up(pj[c]));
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
            const A pc = up(pj[c]);
            const A e = gexp_nonpos<kFma>(pair_z(up(qn[c]), up(km[c]), pc) - mx[c]);  // z <= mx
            s[c] += e;
            acc[c] = madd<kFma>(e, pair_value<A, PIV>(up(vm[c]), pc), acc[c]);
          }
        } else {
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) {
            const A pc = up(pj[c]);
            acc[c] = madd<kFma>(gaussian_weight<A, kFma>(pair_z(up(qn[c]), up(km[c]), pc)),
                                pair_value<A, PIV>(up(vm[c]), pc), acc[c]);
          }
        }
      }
      T* __restrict on = out + n * C;
      if (SOFTMAX) {
        A* __restrict ln = lse + n * C;
        for (int64_t c = 0; c < C; ++c) {
          softmax_finish(mx[c], s[c], acc[c], ln[c]);
          on[c] = down<T>(acc[c]);
        }
      } else {
        for (int64_t c = 0; c < C; ++c) on[c] = down<T>(acc[c]);
      }
    }
    if (bad) bad_index.store(true, std::memory_order_relaxed);
  });
  return bad_index.load();
}

// ----------------------------------------------------------------- backward

// Rows [n0, n1): grad_q, grad_pe; with SCATTER also adds into bk/bv
// (grad_k/grad_v partial sums, type A, owned by the caller's chunk alone).
template <typename T, bool SOFTMAX, bool PIV, bool SCATTER>
void backward_rows(const T* __restrict go, const T* __restrict q, const T* __restrict k, const T* __restrict v,
                   const T* __restrict pe, const int64_t* __restrict idx, const T* __restrict out,
                   const acc_t<T>* __restrict lse, T* __restrict gq, T* __restrict gpe, acc_t<T>* __restrict bk,
                   acc_t<T>* __restrict bv, int64_t n0, int64_t n1, int64_t M, int64_t K, int64_t C,
                   const RowStrides& ld, acc_t<T>* __restrict acc) {
  using A = acc_t<T>;
  for (int64_t n = n0; n < n1; ++n) {
    const T* __restrict qn = q + n * ld.q;
    const T* __restrict gn = go + n * C;
    const T* __restrict on = SOFTMAX ? out + n * C : nullptr;
    const A* __restrict ln = SOFTMAX ? lse + n * C : nullptr;
    const int64_t* __restrict in = idx + n * K;
    std::fill(acc, acc + C, A(0));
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
      A* __restrict bkm = SCATTER ? bk + m * C : nullptr;
      A* __restrict bvm = SCATTER ? bv + m * C : nullptr;
#pragma omp simd
      for (int64_t c = 0; c < C; ++c) {
        A dz, ga;
        pair_grad<A, SOFTMAX, PIV, kFma>(up(qn[c]), up(km[c]), up(vm[c]), up(pj[c]), up(gn[c]), SOFTMAX ? up(on[c]) : A(0),
                                    SOFTMAX ? ln[c] : A(0), dz, ga);
        acc[c] += dz;
        gp[c] = down<T>(PIV ? dz + ga : dz);
        if (SCATTER) {
          bkm[c] -= dz;
          bvm[c] += ga;
        }
      }
    }
    T* __restrict gqn = gq + n * C;
    for (int64_t c = 0; c < C; ++c) gqn[c] = down<T>(acc[c]);
  }
}

// Backward.  Rows are split into P fixed chunks (P = thread count); chunk t
// scatters grad_k/grad_v into its own type-A buffer (for float and double,
// chunk 0 straight into the outputs), and the buffers are summed in chunk
// order (for half types then rounded once): no atomics, bit-identical run to
// run.  Where the extra buffers would exceed kMaxScratch bytes, a second pass
// over key rows through a reverse-neighbour CSR recomputes each pair's grads
// instead (bit-identical for any thread count).
// kMaxScratch: 256 MiB, or the environment variable GRT_ATTENTION_CPU_SCRATCH
// (bytes; 0 forces the CSR pass, which the tests use).

template <typename T, bool SOFTMAX, bool PIV>
void backward_impl(const T* __restrict go, const T* __restrict q, const T* __restrict k, const T* __restrict v,
                   const T* __restrict pe, const int64_t* __restrict idx, const T* __restrict out,
                   const acc_t<T>* __restrict lse, T* __restrict gq, T* __restrict gk, T* __restrict gv,
                   T* __restrict gpe, int64_t N, int64_t M, int64_t K, int64_t C, const RowStrides& ld) {
  using A = acc_t<T>;
  constexpr bool kDirect = std::is_same_v<T, A>;  // chunk 0 accumulates in the outputs themselves
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, K * C));
  const int64_t P = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (N + grain - 1) / grain));
  const int64_t nbuf = kDirect ? P - 1 : P;
  const int64_t limit = max_scratch();
  if (limit > 0 && nbuf * 2 * M * C * static_cast<int64_t>(sizeof(A)) <= limit) {
    std::vector<A> extra(static_cast<size_t>(nbuf * 2 * M * C), A(0));
    // chunk t's grad_k and grad_v buffers
    auto buffer_k = [&](int64_t t) -> A* {
      if constexpr (kDirect) {
        return t == 0 ? gk : extra.data() + (t - 1) * 2 * M * C;
      } else {
        return extra.data() + t * 2 * M * C;
      }
    };
    auto buffer_v = [&](int64_t t) -> A* {
      if constexpr (kDirect) {
        if (t == 0) return gv;
      }
      return buffer_k(t) + M * C;
    };
    at::parallel_for(0, P, 1, [&](int64_t b, int64_t e) {
      std::vector<A> acc(C);
      for (int64_t t = b; t < e; ++t) {
        backward_rows<T, SOFTMAX, PIV, true>(go, q, k, v, pe, idx, out, lse, gq, gpe, buffer_k(t), buffer_v(t),
                                             t * N / P, (t + 1) * N / P, M, K, C, ld, acc.data());
      }
    });
    if (kDirect && P == 1) return;
    // chunk 0's buffers (the outputs themselves for float and double) gather the others, in chunk order
    at::parallel_for(0, M, std::max<int64_t>(1, 16384 / std::max<int64_t>(1, C)), [&](int64_t b, int64_t e) {
      A* __restrict sk = buffer_k(0);
      A* __restrict sv = buffer_v(0);
      for (int64_t t = 1; t < P; ++t) {
        const A* __restrict bk = buffer_k(t);
        const A* __restrict bv = buffer_v(t);
        for (int64_t i = b * C; i < e * C; ++i) {
          sk[i] += bk[i];
          sv[i] += bv[i];
        }
      }
      if constexpr (!kDirect) {
        for (int64_t i = b * C; i < e * C; ++i) {
          gk[i] = down<T>(sk[i]);
          gv[i] = down<T>(sv[i]);
        }
      }
    });
    return;
  }
  at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
    std::vector<A> acc(C);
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

  // pass 2: keys -> grad_k, grad_v, summed in type A and rounded once
  const int64_t kgrain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, C * std::max<int64_t>(1, K)));
  at::parallel_for(0, M, kgrain, [&](int64_t begin, int64_t end) {
    std::vector<A> gk_row(C), gv_row(C);
    A* __restrict gkm = gk_row.data();
    A* __restrict gvm = gv_row.data();
    for (int64_t m = begin; m < end; ++m) {
      std::fill(gkm, gkm + C, A(0));
      std::fill(gvm, gvm + C, A(0));
      const T* __restrict km = k + m * ld.k;
      const T* __restrict vm = v + m * ld.v;
      for (int64_t r = rowptr[m]; r < rowptr[m + 1]; ++r) {
        const int64_t p = pairs[r];
        const int64_t n = p / K;
        const T* __restrict qn = q + n * ld.q;
        const T* __restrict gn = go + n * C;
        const T* __restrict on = SOFTMAX ? out + n * C : nullptr;
        const A* __restrict ln = SOFTMAX ? lse + n * C : nullptr;
        const T* __restrict pj = pe + p * C;
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) {
          A dz, ga;
          pair_grad<A, SOFTMAX, PIV, kFma>(up(qn[c]), up(km[c]), up(vm[c]), up(pj[c]), up(gn[c]), SOFTMAX ? up(on[c]) : A(0),
                                      SOFTMAX ? ln[c] : A(0), dz, ga);
          gkm[c] -= dz;
          gvm[c] += ga;
        }
      }
      for (int64_t c = 0; c < C; ++c) {
        gk[m * C + c] = down<T>(gkm[c]);
        gv[m * C + c] = down<T>(gvm[c]);
      }
    }
  });
}

// Entry points of this instruction set (dtype and mode already resolved by the caller).
template <typename T>
bool forward(bool softmax, bool piv, const T* q, const T* k, const T* v, const T* pe, const int64_t* idx, T* out,
             acc_t<T>* lse, int64_t N, int64_t M, int64_t K, int64_t C, const RowStrides& ld) {
  bool bad = false;
  with_flags(softmax, piv, [&](auto sm, auto pv) {
    bad = forward_rows<T, decltype(sm)::value, decltype(pv)::value>(q, k, v, pe, idx, out, lse, N, M, K, C, ld);
  });
  return bad;
}

template <typename T>
void backward(bool softmax, bool piv, const T* go, const T* q, const T* k, const T* v, const T* pe,
              const int64_t* idx, const T* out, const acc_t<T>* lse, T* gq, T* gk, T* gv, T* gpe, int64_t N, int64_t M,
              int64_t K, int64_t C, const RowStrides& ld) {
  with_flags(softmax, piv, [&](auto sm, auto pv) {
    backward_impl<T, decltype(sm)::value, decltype(pv)::value>(go, q, k, v, pe, idx, out, lse, gq, gk, gv, gpe, N, M,
                                                               K, C, ld);
  });
}
