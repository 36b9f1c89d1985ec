// Fused CPU kernels of SoftNeRF's multi-resolution hash grid (softnerf.model.encoders.HashGrid).
//
// The same maths as the pure-PyTorch HashGrid.forward_torch: per level l, scaled = clamp(x, 0, 1) * R_l,
// base = floor(scaled), frac = scaled - base; the 8 corners c = 4 z + 2 y + x are indexed densely
// (cx + (cy + cz (R_l + 1)) (R_l + 1)) where the level fits the table, else with Instant-NGP's hash
// (cx * 1 ^ cy * 2654435761 ^ cz * 805459861), both reduced with torch.remainder's semantics and offset
// to the level's rows; trilinear weights (wz wy) wx; the level output is multiplied by level_mask[l];
// levels >= `active` are zero. The clamp's gradient passes where 0 <= x <= 1, as torch's does.
//
// Integer exactness: the corner coordinates lie in [0, R_l + 1] (the caller keeps R_l < 2^20). A hashed
// level's size is a power of two <= 2^30, so its remainder depends only on the low 32 bits of the int64
// products: uint32 arithmetic gives torch's rows exactly. A dense level has (R_l + 1)^3 <= 2^30 rows, so
// its uint32 index is exact too and below twice the size (one conditional subtraction). Other levels (a
// hashed size that is not a power of two) take an int64 path with an explicit remainder.
// (For NaN coordinates the rows differ from torch's, but stay inside the level; the outputs are NaN.)
//
// Three operators (torch.ops.softnerf_hash.*, float32, and float64 for the gradient checks):
//   forward(x, table, ...)                    -> out (N, L*F)
//   backward(g, x, table, ...)                -> (grad_x (N, 3), grad_table (rows, F))  [1st derivative]
//   double_backward(vx, vt, g, x, table, ...) -> (d_g, d_table, d_x)                    [of `backward`]
//
// Work is split into tasks (level, range of points), level-major: one level's rows (at most 2^log2_T
// rows) stay in cache while all points visit them. Levels own disjoint rows, so with at least as many
// active levels as threads the table scatter needs no atomics and is deterministic (each level walks its
// points in order, whatever the thread count); only when threads outnumber the active levels is a level
// split across threads, with atomic compare-and-swap adds (never under `deterministic`). grad_x sums over
// levels through one buffer per thread. Within a task, points go in blocks of kB: the block's corners are
// located in vectorisable structure-of-arrays loops (and their rows prefetched) one block ahead of the
// gathers; a row of F features is one GCC vector (F = 2, 4, 8 compiled as such, other F padded).
// Only light headers are included, so that the JIT build takes seconds rather than a minute.

#include <torch/library.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <tuple>
#include <type_traits>
#include <vector>

namespace {

constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;
constexpr int kMaxFeatures = 16;
constexpr int kB = 32;                  // points per block
constexpr int64_t kSerialWork = 8192;   // below this many (point, level) pairs: one thread

#define SN_UNROLL _Pragma("GCC unroll 8")

struct Level {
  float res;         // R_l
  uint32_t res1;     // R_l + 1
  uint32_t res2;     // (R_l + 1)^2
  int64_t size;      // rows of level l
  int64_t offset;    // first row of level l
  int kind;          // kDense, kHashPow2, kHashOther
  double mask;       // level_mask[l]
};
constexpr int kDense = 0, kHashPow2 = 1, kHashOther = 2;

struct Levels {
  int n_levels = 0;
  int active = 0;
  int features = 0;
  std::vector<Level> level;
};

Levels make_levels(const at::Tensor& table, at::IntArrayRef resolutions, at::IntArrayRef sizes,
                   at::IntArrayRef offsets, at::IntArrayRef dense, at::ArrayRef<double> mask, int64_t active) {
  Levels lv;
  lv.n_levels = static_cast<int>(resolutions.size());
  TORCH_CHECK(sizes.size() == resolutions.size() && offsets.size() == resolutions.size() &&
                  dense.size() == resolutions.size() && mask.size() == resolutions.size(),
              "softnerf_hash: level arrays of different lengths");
  TORCH_CHECK(active >= 0 && active <= lv.n_levels, "softnerf_hash: bad active level count");
  lv.active = static_cast<int>(active);
  TORCH_CHECK(table.dim() == 2, "softnerf_hash: table must be (rows, F)");
  lv.features = static_cast<int>(table.size(1));
  TORCH_CHECK(table.size(0) < (int64_t(1) << 32), "softnerf_hash: the table must have fewer than 2^32 rows");
  TORCH_CHECK(lv.features >= 1 && lv.features <= kMaxFeatures, "softnerf_hash: features per level must be 1..",
              kMaxFeatures);
  std::vector<std::pair<int64_t, int64_t>> ranges;
  for (int l = 0; l < lv.n_levels; ++l) ranges.emplace_back(offsets[l], offsets[l] + sizes[l]);
  std::sort(ranges.begin(), ranges.end());
  for (size_t i = 1; i < ranges.size(); ++i) {
    TORCH_CHECK(ranges[i].first >= ranges[i - 1].second, "softnerf_hash: levels must own disjoint rows");
  }
  for (int l = 0; l < lv.n_levels; ++l) {
    const int64_t r = resolutions[l], s = sizes[l];
    TORCH_CHECK(r >= 1 && r < (int64_t(1) << 20), "softnerf_hash: resolution outside 1..2^20");
    TORCH_CHECK(s > 0 && offsets[l] >= 0 && offsets[l] + s <= table.size(0),
                "softnerf_hash: level rows outside the table");
    int kind;
    if (dense[l]) {
      TORCH_CHECK((r + 1) * (r + 1) * (r + 1) == s && s <= (int64_t(1) << 30),
                  "softnerf_hash: a dense level must have (R + 1)^3 <= 2^30 rows");
      kind = kDense;
    } else {
      kind = ((s & (s - 1)) == 0 && s <= (int64_t(1) << 30)) ? kHashPow2 : kHashOther;
    }
    lv.level.push_back(Level{static_cast<float>(r), static_cast<uint32_t>(r + 1),
                             static_cast<uint32_t>((r + 1) * (r + 1)), s, offsets[l], kind, mask[l]});
  }
  return lv;
}

// torch.remainder for a positive divisor: the result lies in [0, m)
inline int64_t py_mod(int64_t a, int64_t m) {
  const int64_t r = a % m;
  return r < 0 ? r + m : r;
}

// One level's cells for a block of kB points, structure of arrays (lane p = point n0 + p).
template <typename T>
struct Block {
  uint32_t row[8][kB];  // table row of corner c = 4 z + 2 y + x (the table has < 2^32 rows)
  T w[8][kB];           // its trilinear weight (wz wy) wx
  T a[3][2][kB];        // per-axis weights: a[d][0] = 1 - frac_d, a[d][1] = frac_d
  T scale[3][kB];       // d scaled_d / d x_d: R_l where 0 <= x_d <= 1, else 0
};

// x (N, 3) rows [n0, n0 + nb) -> xs[3][kB], zero padded
template <typename T>
inline void load_soa(const T* x, int64_t n0, int nb, T xs[3][kB]) {
  for (int p = 0; p < kB; ++p) {
    for (int d = 0; d < 3; ++d) xs[d][p] = p < nb ? x[(n0 + p) * 3 + d] : T(0);
  }
}

template <typename T>
void locate(const T xs[3][kB], const Level& lev, Block<T>& b) {
  const T r = static_cast<T>(lev.res);
  int32_t base[3][kB];
  for (int d = 0; d < 3; ++d) {
    for (int p = 0; p < kB; ++p) {
      // branch-free so that it vectorises: max/min keep NaN as torch.clamp does, and for s >= 0
      // truncation is floor (NaN gives INT32_MIN and NaN weights)
      const T xv = xs[d][p];
      const bool inside = (xv >= T(0)) & (xv <= T(1));
      const T xc = std::min(std::max(xv, T(0)), T(1));
      const T s = xc * r;
      const int32_t bi = static_cast<int32_t>(s);
      const T f = s - static_cast<T>(bi);
      base[d][p] = bi;
      b.a[d][0][p] = T(1) - f;
      b.a[d][1][p] = f;
      b.scale[d][p] = inside ? r : T(0);
    }
  }
  SN_UNROLL
  for (int c = 0; c < 8; ++c) {
    const int i = c & 1, j = (c >> 1) & 1, k = (c >> 2) & 1;
    for (int p = 0; p < kB; ++p) b.w[c][p] = (b.a[2][k][p] * b.a[1][j][p]) * b.a[0][i][p];
  }
  const int64_t offset = lev.offset;
  if (lev.kind == kDense) {
    const uint32_t r1 = lev.res1, r2 = lev.res2, size = static_cast<uint32_t>(lev.size);
    uint32_t lin[kB];
    for (int p = 0; p < kB; ++p) {
      lin[p] = static_cast<uint32_t>(base[0][p]) + static_cast<uint32_t>(base[1][p]) * r1 +
               static_cast<uint32_t>(base[2][p]) * r2;
    }
    bool wild = false;
    SN_UNROLL
    for (int c = 0; c < 8; ++c) {
      const uint32_t add = static_cast<uint32_t>(c & 1) + static_cast<uint32_t>((c >> 1) & 1) * r1 +
                           static_cast<uint32_t>((c >> 2) & 1) * r2;
      for (int p = 0; p < kB; ++p) {
        uint32_t idx = lin[p] + add;
        idx = idx >= size ? idx - size : idx;  // corners reach R + 1 only where x = 1
        wild |= idx >= size;
        b.row[c][p] = static_cast<uint32_t>(static_cast<int64_t>(idx) + offset);
      }
    }
    if (wild) {  // only for NaN coordinates: keep the rows inside the level
      for (int c = 0; c < 8; ++c) {
        for (int p = 0; p < kB; ++p) {
          const int64_t idx = static_cast<int64_t>(b.row[c][p]) - offset;
          if (idx >= lev.size) b.row[c][p] = static_cast<uint32_t>(idx % lev.size + offset);
        }
      }
    }
  } else if (lev.kind == kHashPow2) {
    const uint32_t m = static_cast<uint32_t>(lev.size - 1);
    SN_UNROLL
    for (int c = 0; c < 8; ++c) {
      const uint32_t i = c & 1, j = (c >> 1) & 1, k = (c >> 2) & 1;
      for (int p = 0; p < kB; ++p) {
        const uint32_t h = (static_cast<uint32_t>(base[0][p]) + i) ^
                           ((static_cast<uint32_t>(base[1][p]) + j) * kPrime1) ^
                           ((static_cast<uint32_t>(base[2][p]) + k) * kPrime2);
        b.row[c][p] = static_cast<uint32_t>(static_cast<int64_t>(h & m) + offset);
      }
    }
  } else {  // int64 wrapping products and torch's remainder, as torch computes them
    for (int c = 0; c < 8; ++c) {
      const uint64_t i = c & 1, j = (c >> 1) & 1, k = (c >> 2) & 1;
      for (int p = 0; p < kB; ++p) {
        const uint64_t h = (static_cast<uint64_t>(static_cast<int64_t>(base[0][p])) + i) ^
                           ((static_cast<uint64_t>(static_cast<int64_t>(base[1][p])) + j) * 2654435761ull) ^
                           ((static_cast<uint64_t>(static_cast<int64_t>(base[2][p])) + k) * 805459861ull);
        b.row[c][p] = static_cast<uint32_t>(py_mod(static_cast<int64_t>(h), lev.size) + offset);
      }
    }
  }
}

// What the tasks' bodies will read or write, to be prefetched one block ahead: table-shaped arrays at the
// corners' rows, and (N, L*F) arrays at the points' slices of the level
template <typename T>
struct Streams {
  const T* rows_a = nullptr;
  const T* rows_b = nullptr;
  T* rows_w = nullptr;
  const T* points_r = nullptr;
  T* points_w = nullptr;
};

template <typename T>
inline void prefetch(const Block<T>& b, int64_t n0, int nb, int l, int F, int64_t LF, const Streams<T>& s) {
  for (int c = 0; c < 8; c += 2) {  // corners c and c + 1 are mostly neighbouring rows
    for (int p = 0; p < nb; ++p) {
      const size_t off = static_cast<size_t>(b.row[c][p]) * F;
      if (s.rows_a != nullptr) __builtin_prefetch(s.rows_a + off, 0, 3);
      if (s.rows_b != nullptr) __builtin_prefetch(s.rows_b + off, 0, 3);
      if (s.rows_w != nullptr) __builtin_prefetch(s.rows_w + off, 1, 3);
    }
  }
  for (int p = 0; p < nb; ++p) {
    const int64_t off = (n0 + p) * LF + l * F;
    if (s.points_r != nullptr) __builtin_prefetch(s.points_r + off, 0, 3);
    if (s.points_w != nullptr) __builtin_prefetch(s.points_w + off, 1, 3);
  }
}

// d w_c / d frac_d for the 8 corners: dw[d][c][p]
template <typename T>
inline void weight_grads(const Block<T>& b, T dw[3][8][kB]) {
  SN_UNROLL
  for (int c = 0; c < 8; ++c) {
    const int i = c & 1, j = (c >> 1) & 1, k = (c >> 2) & 1;
    const T sx = i ? T(1) : T(-1), sy = j ? T(1) : T(-1), sz = k ? T(1) : T(-1);
    for (int p = 0; p < kB; ++p) {
      dw[0][c][p] = sx * (b.a[1][j][p] * b.a[2][k][p]);
      dw[1][c][p] = sy * (b.a[0][i][p] * b.a[2][k][p]);
      dw[2][c][p] = sz * (b.a[0][i][p] * b.a[1][j][p]);
    }
  }
}

template <typename T>
inline void atomic_add(T* addr, T value) {
  static_assert(sizeof(T) == 4 || sizeof(T) == 8, "float or double");
  using U = std::conditional_t<sizeof(T) == 4, uint32_t, uint64_t>;
  U* a = reinterpret_cast<U*>(addr);
  U expected = __atomic_load_n(a, __ATOMIC_RELAXED);
  U desired;
  do {
    T current;
    std::memcpy(&current, &expected, sizeof(T));
    const T sum = current + value;
    std::memcpy(&desired, &sum, sizeof(T));
  } while (!__atomic_compare_exchange_n(a, &expected, desired, true, __ATOMIC_RELAXED, __ATOMIC_RELAXED));
}

// A row of F features as one GCC vector (portable vector extensions): FT lanes for the compile-time
// feature counts, else kMaxFeatures lanes of which the first F are loaded and stored (zeros beyond).
template <typename T, int FT>
struct Rows {
  static constexpr int W = FT > 0 ? FT : kMaxFeatures;
  typedef T V __attribute__((vector_size(sizeof(T) * W)));
  static inline V zero() { return V{}; }
  static inline V load(const T* p, int F) {
    V v{};
    std::memcpy(&v, p, sizeof(T) * (FT > 0 ? FT : F));
    return v;
  }
  static inline void store(T* p, V v, int F) { std::memcpy(p, &v, sizeof(T) * (FT > 0 ? FT : F)); }
  static inline T sum(V v) {
    T s = T(0);
    for (int f = 0; f < W; ++f) s += v[f];
    return s;
  }
  // dst[f] += v[f]; atomically where another thread may add to the same row
  static inline void add_to(T* dst, V v, int F, bool atomic) {
    if (atomic) {
      for (int f = 0; f < (FT > 0 ? FT : F); ++f) atomic_add(dst + f, v[f]);
    } else {
      store(dst, load(dst, F) + v, F);
    }
  }
};

// Runs body(level, n0, nb, block, atomic, thread) over tasks (level, range of points) on the threads.
// The block of the next kB points is located (rows prefetched) before `body` sees the current one.
template <typename T, typename Body>
void run_tasks(const T* x, int64_t N, const Levels& lv, bool deterministic, const Streams<T>& streams,
               Body&& body) {
  const int A = lv.active;
  if (A == 0 || N == 0) return;
  const int threads = std::max(1, at::get_num_threads());
  const bool serial = threads == 1 || N * A < kSerialWork;
  int64_t parts = 1;  // point ranges per level
  if (!serial && !deterministic && threads > A) parts = std::min<int64_t>((threads + A - 1) / A, (N + kB - 1) / kB);
  const bool atomic = parts > 1;
  const int F = lv.features;
  auto task_range = [&](int64_t t0, int64_t t1) {
    const int thread = serial ? 0 : at::get_thread_num();
    Block<T> bufs[2];
    T xs[3][kB];
    for (int64_t t = t0; t < t1; ++t) {
      const int l = static_cast<int>(t / parts);
      const int64_t part = t % parts;
      const int64_t begin = N * part / parts, end = N * (part + 1) / parts;
      if (begin >= end) continue;
      const Level& lev = lv.level[l];
      Block<T>* cur = &bufs[0];
      Block<T>* nxt = &bufs[1];
      load_soa(x, begin, static_cast<int>(std::min<int64_t>(kB, end - begin)), xs);
      locate(xs, lev, *cur);
      for (int64_t n0 = begin; n0 < end; n0 += kB) {
        const int nb = static_cast<int>(std::min<int64_t>(kB, end - n0));
        const int64_t n1 = n0 + kB;
        if (n1 < end) {
          const int nb1 = static_cast<int>(std::min<int64_t>(kB, end - n1));
          load_soa(x, n1, nb1, xs);
          locate(xs, lev, *nxt);
          prefetch(*nxt, n1, nb1, l, F, static_cast<int64_t>(lv.n_levels) * F, streams);
        }
        body(l, n0, nb, static_cast<const Block<T>&>(*cur), atomic, thread);
        std::swap(cur, nxt);
      }
    }
  };
  const int64_t tasks = static_cast<int64_t>(A) * parts;
  if (serial) {
    task_range(0, tasks);
  } else {
    at::parallel_for(0, tasks, 1, task_range);
  }
}

// Per-thread (N, 3) accumulators for grad_x (the output itself when one thread runs); `finish` adds them
// into `out`, which the constructor zeroes unless `keep` (then the sums are added to what it holds).
template <typename T>
struct PointAccumulator {
  T* out;
  int64_t N;
  std::vector<std::vector<T>> parts;
  PointAccumulator(T* out_, int64_t N_, bool keep = false) : out(out_), N(out_ != nullptr ? N_ : 0) {
    const int threads = std::max(1, at::get_num_threads());
    if (out != nullptr && !keep) std::fill(out, out + N * 3, T(0));
    if (out != nullptr && threads > 1) {
      parts.resize(threads);
      for (auto& v : parts) v.assign(static_cast<size_t>(N) * 3, T(0));
    }
  }
  T* operator[](int thread) { return parts.empty() ? out : parts[thread].data(); }
  void finish() {
    for (auto& v : parts) {
      for (int64_t i = 0; i < N * 3; ++i) out[i] += v[i];
    }
  }
};

// The level's spatial Jacobian of the features (per frac axis), from the 8 corner rows t[c] and the
// weight derivatives dw[d][c][p] = s_d * (product of the other two axes' weights): differences along
// each axis, weighted: J_x = sum_{j,k} dw[0][4k+2j+1] (t[4k+2j+1] - t[4k+2j]), and so on.
template <typename V, typename T>
inline void jacobian(const V t[8], const T dw[3][8][kB], int p, V& jx, V& jy, V& jz) {
  jx = dw[0][1][p] * (t[1] - t[0]) + dw[0][3][p] * (t[3] - t[2]) + dw[0][5][p] * (t[5] - t[4]) +
       dw[0][7][p] * (t[7] - t[6]);
  jy = dw[1][2][p] * (t[2] - t[0]) + dw[1][3][p] * (t[3] - t[1]) + dw[1][6][p] * (t[6] - t[4]) +
       dw[1][7][p] * (t[7] - t[5]);
  jz = dw[2][4][p] * (t[4] - t[0]) + dw[2][5][p] * (t[5] - t[1]) + dw[2][6][p] * (t[6] - t[2]) +
       dw[2][7][p] * (t[7] - t[3]);
}

// The mixed second derivatives sum_c d2 w_c / d f_a d f_b T_c (w is linear in each frac, so
// d2 w_c / d f_a d f_b = s_a s_b w_other): mixed differences of the corner rows weighted by the third
// axis' weights (c = 4 k + 2 j + i; + where the two indices agree, - where they differ)
template <typename V, typename T>
inline void hessian(const V t[8], const T a[3][2][kB], int p, V& kxy, V& kxz, V& kyz) {
  kxy = a[2][0][p] * ((t[0] + t[3]) - (t[1] + t[2])) + a[2][1][p] * ((t[4] + t[7]) - (t[5] + t[6]));
  kxz = a[1][0][p] * ((t[0] + t[5]) - (t[1] + t[4])) + a[1][1][p] * ((t[2] + t[7]) - (t[3] + t[6]));
  kyz = a[0][0][p] * ((t[0] + t[6]) - (t[2] + t[4])) + a[0][1][p] * ((t[1] + t[7]) - (t[3] + t[5]));
}

// d scaled_d / d x_d of level l: R_l where 0 <= x_d <= 1 (torch's clamp passes the gradient there)
template <typename T>
inline T axis_scale(T xv, const Level& lev) {
  return (xv >= T(0) && xv <= T(1)) ? static_cast<T>(lev.res) : T(0);
}

// The forward; with `jac` (N, A, 6, F) it also keeps, per point and active level, the Jacobian of the
// features w.r.t. frac (J_x, J_y, J_z) and their mixed second derivatives (K_xy, K_xz, K_yz): the
// backward passes then read them instead of gathering the corner rows again.
template <typename T, int FT>
void forward_impl(const T* x, const T* table, T* out, T* jac, int64_t N, const Levels& lv) {
  const int F = FT > 0 ? FT : lv.features;
  const int64_t LF = static_cast<int64_t>(lv.n_levels) * F;
  const int A = lv.active;
  Streams<T> streams;
  streams.rows_a = table;
  streams.points_w = out;
  run_tasks(x, N, lv, false, streams, [&](int l, int64_t n0, int nb, const Block<T>& b, bool, int) {
    using R = Rows<T, FT>;
    using V = typename R::V;
    const T m = static_cast<T>(lv.level[l].mask);
    T dw[3][8][kB];
    if (jac != nullptr) weight_grads(b, dw);
    for (int p = 0; p < nb; ++p) {
      V t[8], acc = R::zero();
      SN_UNROLL
      for (int c = 0; c < 8; ++c) {
        t[c] = R::load(table + static_cast<size_t>(b.row[c][p]) * F, F);
        acc += b.w[c][p] * t[c];
      }
      R::store(out + (n0 + p) * LF + l * F, acc * m, F);
      if (jac != nullptr) {
        V j[6];
        jacobian(t, dw, p, j[0], j[1], j[2]);
        hessian(t, b.a, p, j[3], j[4], j[5]);
        T* o = jac + ((n0 + p) * A + l) * 6 * F;
        for (int k = 0; k < 6; ++k) R::store(o + k * F, j[k], F);
      }
    }
  });
  if (lv.active < lv.n_levels) {
    for (int64_t n = 0; n < N; ++n) std::fill(out + n * LF + lv.active * F, out + (n + 1) * LF, T(0));
  }
}

// grad_x from the kept Jacobians: dx_d = sum_l R_l [0 <= x_d <= 1] m_l g_l . J_ld (dense, per point)
template <typename T, int FT>
void grad_x_from_jac(const T* g, const T* x, const T* jac, T* gx, int64_t N, const Levels& lv) {
  const int F = FT > 0 ? FT : lv.features;
  const int64_t LF = static_cast<int64_t>(lv.n_levels) * F;
  const int A = lv.active;
  using R = Rows<T, FT>;
  at::parallel_for(0, N, 1024, [&](int64_t begin, int64_t end) {
    for (int64_t n = begin; n < end; ++n) {
      T d[3] = {T(0), T(0), T(0)};
      for (int l = 0; l < A; ++l) {
        const Level& lev = lv.level[l];
        const auto gm = R::load(g + n * LF + l * F, F) * static_cast<T>(lev.mask);
        const T* j = jac + (n * A + l) * 6 * F;
        for (int e = 0; e < 3; ++e) d[e] += axis_scale(x[n * 3 + e], lev) * R::sum(gm * R::load(j + e * F, F));
      }
      for (int e = 0; e < 3; ++e) gx[n * 3 + e] = d[e];
    }
  });
}

// Zero the table rows outside the active levels (inactive levels, and any gap): they get no gradient;
// the active levels' rows are zeroed by their tasks
template <typename T>
void zero_other_rows(T* t, int64_t rows, const Levels& lv) {
  const int F = lv.features;
  std::vector<std::pair<int64_t, int64_t>> covered;
  for (int l = 0; l < lv.active; ++l) covered.emplace_back(lv.level[l].offset, lv.level[l].offset + lv.level[l].size);
  std::sort(covered.begin(), covered.end());
  int64_t at = 0;
  for (const auto& [begin, end] : covered) {
    if (begin > at) std::fill(t + at * F, t + begin * F, T(0));
    at = std::max(at, end);
  }
  if (rows > at) std::fill(t + at * F, t + rows * F, T(0));
}

// The table gradient: scatter-adds of (weight * g) into the corner rows, level-major; each level's rows
// are zeroed by the task that owns the level just before its points add to them (while they are in
// cache), or all up front when a level is split between threads.
template <typename T, int FT, typename Weight>
void scatter_table(const T* g, const T* x, T* gt, int64_t rows, int64_t N, const Levels& lv,
                   bool deterministic, Weight&& weight) {
  const int F = FT > 0 ? FT : lv.features;
  const int64_t LF = static_cast<int64_t>(lv.n_levels) * F;
  zero_other_rows(gt, rows, lv);
  Streams<T> streams;
  streams.rows_w = gt;
  streams.points_r = g;
  // run_tasks splits a level between threads only when threads outnumber levels (and not deterministic)
  const bool split = !deterministic && at::get_num_threads() > lv.active;
  if (split) {
    for (int l = 0; l < lv.active; ++l) {
      std::fill(gt + lv.level[l].offset * F, gt + (lv.level[l].offset + lv.level[l].size) * F, T(0));
    }
  }
  run_tasks(x, N, lv, deterministic, streams,
            [&](int l, int64_t n0, int nb, const Block<T>& b, bool atomic, int) {
    using R = Rows<T, FT>;
    const Level& lev = lv.level[l];
    if (!split && n0 == 0) std::fill(gt + lev.offset * F, gt + (lev.offset + lev.size) * F, T(0));
    const T m = static_cast<T>(lev.mask);
    T wc[8][kB];
    weight(b, n0, nb, wc);
    for (int p = 0; p < nb; ++p) {
      const auto gm = R::load(g + (n0 + p) * LF + l * F, F) * m;
      SN_UNROLL
      for (int c = 0; c < 8; ++c) R::add_to(gt + static_cast<size_t>(b.row[c][p]) * F, wc[c][p] * gm, F, atomic);
    }
  });
}

// The first derivative, given the forward's kept Jacobians `jac` (needed for gx):
// gx (N, 3) = dL/dx, gt (rows, F) = dL/dtable for dL/dF_g = g.
template <typename T, int FT>
void backward_impl(const T* g, const T* x, const T* jac, T* gx, T* gt, int64_t rows, int64_t N,
                   const Levels& lv, bool deterministic) {
  if (gt != nullptr) {
    scatter_table<T, FT>(g, x, gt, rows, N, lv, deterministic,
                         [](const Block<T>& b, int64_t, int, T wc[8][kB]) { std::memcpy(wc, b.w, sizeof(b.w)); });
  }
  if (gx != nullptr) grad_x_from_jac<T, FT>(g, x, jac, gx, N, lv);
}

// The backward of backward_impl's outputs: vx (N, 3) reaches grad_x, vt (rows, F) reaches grad_table
// (either may be absent). Outputs: d_g (N, L*F), d_table (rows, F), d_x (N, 3).
// With v_d = vx_d R_l [0 <= x_d <= 1] and u_c = v . d w_c / d frac:
//   d_g = m sum_c u_c T_c = m sum_d v_d J_d;   d_table[c] += u_c m g;
//   d_x_e = R_l [..] sum_{d != e} v_d m g . K_de  (K: the kept mixed second derivatives);
// vt adds d_g += m sum_c w_c vt_c and d_x_d += R_l [..] m g . sum_c d w_c / d frac_d vt_c (gathered).
template <typename T, int FT>
void double_backward_impl(const T* vx, const T* vt, const T* g, const T* x, const T* table, const T* jac,
                          T* dg, T* dt, T* dx_out, int64_t rows, int64_t N, const Levels& lv,
                          bool deterministic) {
  const int F = FT > 0 ? FT : lv.features;
  const int64_t LF = static_cast<int64_t>(lv.n_levels) * F;
  const int A = lv.active;
  using R = Rows<T, FT>;
  using V = typename R::V;
  if (dt != nullptr) {  // only vx reaches the table (grad_table does not depend on it)
    scatter_table<T, FT>(g, x, dt, rows, N, lv, deterministic,
                         [&](const Block<T>& b, int64_t n0, int nb, T wc[8][kB]) {
      T dw[3][8][kB], vs[3][kB];
      weight_grads(b, dw);
      load_soa(vx, n0, nb, vs);
      for (int d = 0; d < 3; ++d) {
        for (int p = 0; p < kB; ++p) vs[d][p] *= b.scale[d][p];
      }
      SN_UNROLL
      for (int c = 0; c < 8; ++c) {
        for (int p = 0; p < kB; ++p) wc[c][p] = vs[0][p] * dw[0][c][p] + vs[1][p] * dw[1][c][p] + vs[2][p] * dw[2][c][p];
      }
    });
  }
  // the dense part from the kept Jacobians: d_g (all of it; vt adds below) and vx's d_x
  if (dg != nullptr || dx_out != nullptr) {
    at::parallel_for(0, N, 1024, [&](int64_t begin, int64_t end) {
      for (int64_t n = begin; n < end; ++n) {
        T e3[3] = {T(0), T(0), T(0)};
        for (int l = 0; l < A; ++l) {
          const Level& lev = lv.level[l];
          const T m = static_cast<T>(lev.mask);
          V acc = R::zero();
          if (vx != nullptr) {
            T vs[3], sc[3];
            for (int d = 0; d < 3; ++d) {
              sc[d] = axis_scale(x[n * 3 + d], lev);
              vs[d] = vx[n * 3 + d] * sc[d];
            }
            const T* j = jac + (n * A + l) * 6 * F;
            acc = vs[0] * R::load(j, F) + vs[1] * R::load(j + F, F) + vs[2] * R::load(j + 2 * F, F);
            if (dx_out != nullptr) {
              const V gm = R::load(g + n * LF + l * F, F) * m;
              const T hxy = R::sum(gm * R::load(j + 3 * F, F)), hxz = R::sum(gm * R::load(j + 4 * F, F)),
                      hyz = R::sum(gm * R::load(j + 5 * F, F));
              e3[0] += sc[0] * (vs[1] * hxy + vs[2] * hxz);
              e3[1] += sc[1] * (vs[0] * hxy + vs[2] * hyz);
              e3[2] += sc[2] * (vs[0] * hxz + vs[1] * hyz);
            }
          }
          if (dg != nullptr) R::store(dg + n * LF + l * F, acc * m, F);
        }
        if (dg != nullptr) std::fill(dg + n * LF + A * F, dg + (n + 1) * LF, T(0));
        if (dx_out != nullptr) {
          for (int e = 0; e < 3; ++e) dx_out[n * 3 + e] = e3[e];
        }
      }
    });
  }
  if (vt == nullptr || (dg == nullptr && dx_out == nullptr)) return;
  PointAccumulator<T> dx(dx_out, N, /*keep=*/true);
  Streams<T> streams;
  streams.rows_a = vt;
  streams.points_r = g;
  run_tasks(x, N, lv, deterministic, streams,
            [&](int l, int64_t n0, int nb, const Block<T>& b, bool, int thread) {
    const T m = static_cast<T>(lv.level[l].mask);
    T dw[3][8][kB];
    weight_grads(b, dw);
    T* dxp = dx_out != nullptr ? dx[thread] : nullptr;
    for (int p = 0; p < nb; ++p) {
      V u[8], acc = R::zero();
      SN_UNROLL
      for (int c = 0; c < 8; ++c) {
        u[c] = R::load(vt + static_cast<size_t>(b.row[c][p]) * F, F);
        acc += b.w[c][p] * u[c];
      }
      if (dg != nullptr) {
        T* o = dg + (n0 + p) * LF + l * F;
        R::store(o, R::load(o, F) + acc * m, F);
      }
      if (dxp != nullptr) {
        V j0, j1, j2;
        jacobian(u, dw, p, j0, j1, j2);
        const V gm = R::load(g + (n0 + p) * LF + l * F, F) * m;
        T* o = dxp + (n0 + p) * 3;
        o[0] += b.scale[0][p] * R::sum(gm * j0);
        o[1] += b.scale[1][p] * R::sum(gm * j1);
        o[2] += b.scale[2][p] * R::sum(gm * j2);
      }
    }
  });
  dx.finish();
}

// float: the usual feature counts as compile-time constants, others at run time; double (the gradient
// checks): run time only, to keep the build short
template <typename T, typename Fn>
void dispatch_features(int F, Fn&& fn) {
  if constexpr (std::is_same_v<T, float>) {
    switch (F) {
      case 2: fn(std::integral_constant<int, 2>()); return;
      case 4: fn(std::integral_constant<int, 4>()); return;
      case 8: fn(std::integral_constant<int, 8>()); return;
      default: break;
    }
  }
  fn(std::integral_constant<int, 0>());
}

template <typename Fn>
void dispatch(const at::Tensor& x, int F, Fn&& fn) {
  if (x.scalar_type() == at::kFloat) {
    dispatch_features<float>(F, [&](auto ft) { fn(float(), ft); });
  } else {
    dispatch_features<double>(F, [&](auto ft) { fn(double(), ft); });
  }
}

void check_inputs(const at::Tensor& x, const at::Tensor& table) {
  TORCH_CHECK(x.device().is_cpu() && table.device().is_cpu(), "softnerf_hash: CPU tensors only");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3, "softnerf_hash: x must be (N, 3)");
  TORCH_CHECK(x.scalar_type() == table.scalar_type(), "softnerf_hash: x and table of different dtypes");
  TORCH_CHECK(x.scalar_type() == at::kFloat || x.scalar_type() == at::kDouble,
              "softnerf_hash: float32 or float64 only");
  TORCH_CHECK(x.is_contiguous() && table.is_contiguous(), "softnerf_hash: contiguous tensors only");
}

void check_like(const at::Tensor& t, const at::Tensor& like, at::IntArrayRef shape, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == like.scalar_type() && t.is_contiguous() &&
                  t.sizes() == shape,
              "softnerf_hash: ", name, " must be a contiguous CPU tensor of shape ", shape, " and dtype ",
              like.scalar_type());
}

template <typename T>
T* ptr_or_null(const c10::optional<at::Tensor>& t) {
  return t.has_value() ? t->data_ptr<T>() : nullptr;
}

void check_jac(const c10::optional<at::Tensor>& jac, const at::Tensor& x, const Levels& lv) {
  TORCH_CHECK(jac.has_value(), "softnerf_hash: the forward's Jacobians are needed for the gradient to x");
  check_like(*jac, x, {x.size(0), static_cast<int64_t>(lv.active), 6, static_cast<int64_t>(lv.features)},
             "jac");
}

std::tuple<at::Tensor, at::Tensor> hash_forward(const at::Tensor& x, const at::Tensor& table,
                                                at::IntArrayRef resolutions, at::IntArrayRef sizes,
                                                at::IntArrayRef offsets, at::IntArrayRef dense,
                                                at::ArrayRef<double> mask, int64_t active, bool with_jac) {
  check_inputs(x, table);
  const Levels lv = make_levels(table, resolutions, sizes, offsets, dense, mask, active);
  const int64_t N = x.size(0);
  at::Tensor out = at::empty({N, static_cast<int64_t>(lv.n_levels) * lv.features}, x.options());
  c10::optional<at::Tensor> jac;
  if (with_jac) jac = at::empty({N, static_cast<int64_t>(lv.active), 6, static_cast<int64_t>(lv.features)}, x.options());
  dispatch(x, lv.features, [&](auto t, auto ft) {
    using T = decltype(t);
    forward_impl<T, decltype(ft)::value>(x.data_ptr<T>(), table.data_ptr<T>(), out.data_ptr<T>(),
                                         ptr_or_null<T>(jac), N, lv);
  });
  return {out, jac.value_or(at::Tensor())};
}

std::tuple<at::Tensor, at::Tensor> hash_backward(const at::Tensor& g, const at::Tensor& x, const at::Tensor& table,
                                                 const c10::optional<at::Tensor>& jac, at::IntArrayRef resolutions,
                                                 at::IntArrayRef sizes, at::IntArrayRef offsets,
                                                 at::IntArrayRef dense, at::ArrayRef<double> mask, int64_t active,
                                                 bool need_x, bool need_table, bool deterministic) {
  check_inputs(x, table);
  const Levels lv = make_levels(table, resolutions, sizes, offsets, dense, mask, active);
  const int64_t N = x.size(0);
  check_like(g, x, {N, static_cast<int64_t>(lv.n_levels) * lv.features}, "grad_output");
  if (need_x) check_jac(jac, x, lv);
  c10::optional<at::Tensor> gx, gt;  // undefined (None in Python) where not asked for
  if (need_x) gx = at::empty({N, 3}, x.options());
  if (need_table) gt = at::empty(table.sizes(), table.options());  // zeroed by the kernel
  dispatch(x, lv.features, [&](auto t, auto ft) {
    using T = decltype(t);
    backward_impl<T, decltype(ft)::value>(g.data_ptr<T>(), x.data_ptr<T>(), ptr_or_null<T>(jac),
                                          ptr_or_null<T>(gx), ptr_or_null<T>(gt), table.size(0), N, lv,
                                          deterministic);
  });
  return {gx.value_or(at::Tensor()), gt.value_or(at::Tensor())};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> hash_double_backward(
    const c10::optional<at::Tensor>& vx, const c10::optional<at::Tensor>& vt, const at::Tensor& g,
    const at::Tensor& x, const at::Tensor& table, const c10::optional<at::Tensor>& jac,
    at::IntArrayRef resolutions, at::IntArrayRef sizes, at::IntArrayRef offsets, at::IntArrayRef dense,
    at::ArrayRef<double> mask, int64_t active, bool need_g, bool need_table, bool need_x, bool deterministic) {
  check_inputs(x, table);
  const Levels lv = make_levels(table, resolutions, sizes, offsets, dense, mask, active);
  const int64_t N = x.size(0);
  check_like(g, x, {N, static_cast<int64_t>(lv.n_levels) * lv.features}, "g");
  if (vx.has_value()) {
    check_like(*vx, x, {N, 3}, "grad of grad_x");
    check_jac(jac, x, lv);
  }
  if (vt.has_value()) check_like(*vt, table, table.sizes(), "grad of grad_table");
  c10::optional<at::Tensor> dg, dt, dx;
  if (need_g) dg = at::empty(g.sizes(), g.options());
  if (need_table && vx.has_value()) dt = at::empty(table.sizes(), table.options());  // zeroed by the kernel
  if (need_table && !vx.has_value()) dt = at::zeros(table.sizes(), table.options());
  if (need_x) dx = at::empty({N, 3}, x.options());
  dispatch(x, lv.features, [&](auto t, auto ft) {
    using T = decltype(t);
    double_backward_impl<T, decltype(ft)::value>(
        ptr_or_null<T>(vx), ptr_or_null<T>(vt), g.data_ptr<T>(), x.data_ptr<T>(), table.data_ptr<T>(),
        ptr_or_null<T>(jac), ptr_or_null<T>(dg), vx.has_value() ? ptr_or_null<T>(dt) : nullptr,
        ptr_or_null<T>(dx), table.size(0), N, lv, deterministic);
  });
  return {dg.value_or(at::Tensor()), dt.value_or(at::Tensor()), dx.value_or(at::Tensor())};
}

}  // namespace

TORCH_LIBRARY(softnerf_hash, m) {
  m.def(
      "forward(Tensor x, Tensor table, int[] resolutions, int[] sizes, int[] offsets, int[] dense, "
      "float[] mask, int active, bool with_jac) -> (Tensor, Tensor)");
  m.def(
      "backward(Tensor g, Tensor x, Tensor table, Tensor? jac, int[] resolutions, int[] sizes, int[] offsets, "
      "int[] dense, float[] mask, int active, bool need_x, bool need_table, bool deterministic) -> (Tensor, Tensor)");
  m.def(
      "double_backward(Tensor? vx, Tensor? vt, Tensor g, Tensor x, Tensor table, Tensor? jac, int[] resolutions, "
      "int[] sizes, int[] offsets, int[] dense, float[] mask, int active, bool need_g, bool need_table, "
      "bool need_x, bool deterministic) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(softnerf_hash, CPU, m) {
  m.impl("forward", &hash_forward);
  m.impl("backward", &hash_backward);
  m.impl("double_backward", &hash_double_backward);
}
