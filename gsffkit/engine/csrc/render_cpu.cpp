// Kernels of the compiled CPU rasterizer (see render_cpu.h and gsffkit/engine/render/api.py).
//
// Layout: each 16x16 tile is composited Gaussian-major: for every Gaussian of the tile's
// depth-sorted list, the rows of its pixel rectangle are processed as lane groups whose
// per-pixel state (T, colour, depth, stop index) lives in tile-local arrays, so the lane loop
// is branch-free and vectorises. The forward uses one 16-lane group per tile row for every
// entry; the backward uses 8-lane groups for a rectangle inside one 8-pixel half of the tile
// rows and 16-lane groups for one straddling both halves (decided once per (Gaussian, tile)
// entry). The row-independent column terms (dx, a dx^2, the column mask) are computed once
// per entry. Each entry's rows are done in two passes: alpha and its tests for all rows
// first (independent long exp chains the out-of-order core overlaps; in the forward one
// entry ahead of its blend), then the blend (forward) or gradient (backward) pass. Alpha is
// computed in base 2 (t = -m log2(e) / 2 from a pre-scaled conic, 2^t by vexp2()). Lane
// masks are mask registers with AVX-512 and vectors of all-ones lanes elsewhere (Masks<V>).
// Projection, binning and compositing allocate nothing when the Raster is reused (the Python
// side keeps a small pool); tile lists are prefetched a few entries ahead.
//
// The file must be compiled with -ffp-contract=off: the forward, the feature pass and the
// backward recompute alpha with the same inline functions and their skip decisions must agree
// bit for bit. Fused multiply-adds appear only where written out (vfma(): the exponent and
// its polynomial, which are the same inline code in every pass, and accumulations no skip
// decision reads). 8- and 16-lane groups compute the same lane-wise operations, so the group
// width never changes a value.
#include "render_cpu.h"
#include "simd.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <limits>
#include <type_traits>
#include <cstdio>
#include <dirent.h>
#include <unistd.h>

#if defined(__AVX__)
#include <immintrin.h>
#endif

#ifdef _OPENMP
#include <omp.h>
#endif

namespace gsffcpu {

// Runnable threads of this process (Linux: state R in /proc/self/task/*/stat): the caller and
// whichever of its OpenMP or torch helpers are spinning right now.
int own_running_threads() {
  int n = 0;
  if (DIR* d = opendir("/proc/self/task")) {
    while (const dirent* e = readdir(d)) {
      if (e->d_name[0] == '.') continue;
      char path[64], buf[256];
      std::snprintf(path, sizeof(path), "/proc/self/task/%s/stat", e->d_name);
      if (FILE* fh = std::fopen(path, "r")) {
        const size_t len = std::fread(buf, 1, sizeof(buf) - 1, fh);
        std::fclose(fh);
        buf[len] = 0;
        const char* close = std::strrchr(buf, ')');  // the name may hold spaces or parentheses
        if (close && close[1] == ' ' && close[2] == 'R') ++n;
      }
    }
    closedir(d);
  }
  return n;
}

// Threads for a render call's parallel regions: all of them (p.threads) unless other work
// already keeps every CPU busy, in which case one. /proc/loadavg's count of runnable tasks
// includes this process's own threads, so they are subtracted: counting them made a 2-CPU
// machine with one other busy process render on one thread (engine 27% slower, measured). On
// a machine that others keep busy a parallel region waits at its end for a descheduled
// helper thread, which costs more than running the region on one thread. Read once per
// forward and per backward; the per-thread scan runs only when the machine looks busy.
int short_loop_threads(int nth) {
  if (nth <= 1) return 1;
  int running = 0;
  if (FILE* fh = std::fopen("/proc/loadavg", "r")) {
    double l1, l5, l15;
    if (std::fscanf(fh, "%lf %lf %lf %d", &l1, &l5, &l15, &running) != 4) running = 0;
    std::fclose(fh);
  }
  const long cpus = sysconf(_SC_NPROCESSORS_ONLN);
  if (cpus <= 0 || running - 1 < cpus) return nth;
  return running - own_running_threads() >= cpus ? 1 : nth;
}
namespace {

// The calling thread's index in the current parallel region (0 without OpenMP).
inline int thread_index() {
#ifdef _OPENMP
  return omp_get_thread_num();
#else
  return 0;
#endif
}

// Lane groups of 8 (one AVX2 register) and 16 (one AVX-512 register, a full tile row) pixels;
// GCC/Clang vector extensions lower them to whatever the target has (two AVX2 or four SSE
// registers per 16-lane group without AVX-512). The forward evaluates whole 16-lane tile
// rows for every entry: choosing 8-lane groups for narrow rectangles is an unpredictable
// branch per entry, and packing two rows of one half into a 16-lane group needs two loops
// per entry, both costing more than the lanes they save. The backward, with more work per
// lane, keeps the per-entry width choice.
constexpr int kLanes = 8;
static_assert(kTile == 2 * kLanes, "a tile row is one 16-lane group or two 8-lane halves");
// Per-Gaussian loops shorter than this run on the calling thread: they take well under a
// millisecond, and on a busy machine an OpenMP barrier can cost more than that.
constexpr int64_t kParallelMin = 1 << 17;
// The projection of a SLAM map (tens of thousands of Gaussians) is worth splitting.
constexpr int64_t kParallelMinProject = 1 << 13;

// Feature channels up to which the forward blends features directly into the tile's sums
// (a tile of sums this narrow stays in L1, so the direct blend is the cheaper one); wider
// ones go through per-pixel lists.
constexpr int64_t kDirectFeatMax = 32;
constexpr int kPrefetch = 3;  // tile-list entries fetched ahead in the compositing loops
constexpr float kRadiusCap = 16777216.f;  // 1 << 24, as projection.RADIUS_CAP

// Forward, feature pass and backward evaluate alpha with eval_rows(), so their skip
// decisions agree bit for bit (an entry uses the same group width in every pass).
// Lane groups from the portable vector layer (simd.h): native registers where the target has
// them, pairs of half-width registers elsewhere; the same lane values on every target.
typedef simd::f8 vf;
typedef simd::i8 vi;
typedef simd::f16 vf16;
typedef simd::i16 vi16;
static_assert(simd::lanes<vf>() == kLanes && simd::lanes<vf16>() == kTile, "lane group widths");

template <class VF> struct VecTraits;
template <> struct VecTraits<vf> { typedef vi I; static constexpr int L = kLanes; };
template <> struct VecTraits<vf16> { typedef vi16 I; static constexpr int L = kTile; };
template <class VF> using VI = typename VecTraits<VF>::I;

template <class VF> inline VF splat(float a) { return simd::bcast<VF, float>(a); }
template <class VI_> inline VI_ splati(int32_t a) { return simd::bcast<VI_, int32_t>(a); }
// Lane selects as bit operations (m lanes are all ones or all zeros). The vector ternary
// `m ? a : b` means the same, but GCC lowers it through scalar mask code when AVX-512 is on.
template <class VF> inline VF sel(VI<VF> m, VF a, VF b) {
  return (VF)(((VI<VF>)a & m) | ((VI<VF>)b & ~m));
}
template <class VI_> inline VI_ seli(VI_ m, VI_ a, VI_ b) { return (a & m) | (b & ~m); }
using simd::lane_index;
// a < b ? a : b lane-wise (exactly what minps computes).
inline vf vmin(vf a, vf b) {
#if defined(__AVX__)
  return _mm256_min_ps(a, b);
#else
  return sel<vf>(a < b, a, b);
#endif
}
template <class V> inline V vload(const float* p) { return simd::vload<V>(p); }
template <class V> inline V vloadi(const int32_t* p) { return simd::vload<V>(p); }
template <class V> inline void vstore(float* p, V a) { simd::vstore(p, a); }
template <class V> inline void vstorei(int32_t* p, V a) { simd::vstore(p, a); }
inline int32_t hsum(vi a) { return a[0] + a[1] + a[2] + a[3] + a[4] + a[5] + a[6] + a[7]; }
// Halves of a 16-lane vector (no memory round trip: an address-taken accumulator would be
// kept on the stack across the row loop).
inline vf lo8(vf16 a) { return simd::lo_half(a); }
inline vf hi8(vf16 a) { return simd::hi_half(a); }
inline vi lo8(vi16 a) { return simd::lo_half(a); }
inline vi hi8(vi16 a) { return simd::hi_half(a); }
inline vf16 join8(vf a, vf b) { return simd::join_halves(a, b); }
inline vf16 vmin(vf16 a, vf16 b) {
#if defined(__AVX512F__)
  return _mm512_min_ps(a, b);
#else
  return join8(vmin(lo8(a), lo8(b)), vmin(hi8(a), hi8(b)));
#endif
}
inline int32_t hsum(vi16 a) { return hsum(lo8(a) + hi8(a)); }
// Any lane set (m lanes all ones or all zeros).
inline bool any_lane(vi m) {
#if defined(__AVX__)
  return !_mm256_testz_si256((__m256i)m, (__m256i)m);
#else
  return hsum(m) != 0;
#endif
}
inline bool any_lane(vi16 m) {
#if defined(__AVX512F__)
  return _mm512_test_epi32_mask((__m512i)m, (__m512i)m) != 0;
#else
  return any_lane(lo8(m) | hi8(m));
#endif
}
inline float hsumf(vf a) {
  return ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
}
inline float hsumf(vf16 a) { return hsumf(lo8(a) + hi8(a)); }
// Integer lane sums of two vectors at once (AVX2 hadd tree; integer sums in any order).
inline void hsum2(vi a, vi b, int32_t& sa, int32_t& sb) {
#if defined(__AVX2__)
  const __m256i t = _mm256_hadd_epi32((__m256i)a, (__m256i)b);
  const __m256i u = _mm256_hadd_epi32(t, t);  // lanes 0, 1 (and 4, 5): half sums of a, b
  const __m128i w = _mm_add_epi32(_mm256_castsi256_si128(u), _mm256_extracti128_si256(u, 1));
  sa = _mm_cvtsi128_si32(w);
  sb = _mm_extract_epi32(w, 1);
#else
  sa = hsum(a);
  sb = hsum(b);
#endif
}
inline void hsum2(vi16 a, vi16 b, int32_t& sa, int32_t& sb) { hsum2(lo8(a) + hi8(a), lo8(b) + hi8(b), sa, sb); }
// The 8-lane vector hsumf folds a 16-lane one to (the same first step).
inline vf fold8(vf a) { return a; }
inline vf fold8(vf16 a) { return lo8(a) + hi8(a); }
// out[i] = hsumf(v[i]) for 8 vectors at once: a transpose-and-add tree (AVX hadd) whose
// additions are exactly hsumf's, ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7)), so the
// sums are the same bit for bit; ~9 instructions instead of 8 separate reductions.
inline void hsumf8(const vf* v, float* out) {
#if defined(__AVX__)
  const __m256 t0 = _mm256_hadd_ps(v[0], v[1]), t1 = _mm256_hadd_ps(v[2], v[3]);
  const __m256 t2 = _mm256_hadd_ps(v[4], v[5]), t3 = _mm256_hadd_ps(v[6], v[7]);
  const __m256 u0 = _mm256_hadd_ps(t0, t1), u1 = _mm256_hadd_ps(t2, t3);
  const __m256 lo = _mm256_permute2f128_ps(u0, u1, 0x20), hi = _mm256_permute2f128_ps(u0, u1, 0x31);
  _mm256_storeu_ps(out, _mm256_add_ps(lo, hi));
#else
  for (int i = 0; i < 8; ++i) out[i] = hsumf(v[i]);
#endif
}

// a * b + c: one fused multiply-add where the target has FMA (the exp polynomial and the
// backward's accumulations; the polynomial is the same inline code in forward and backward,
// so their results still agree bit for bit).
inline vf vfma(vf a, vf b, vf c) {
#if defined(__FMA__) && defined(__AVX__)
  return _mm256_fmadd_ps(a, b, c);
#else
  return a * b + c;
#endif
}
inline vf16 vfma(vf16 a, vf16 b, vf16 c) {
#if defined(__AVX512F__)
  return _mm512_fmadd_ps(a, b, c);
#elif defined(__FMA__) && defined(__AVX__)
  return join8(_mm256_fmadd_ps(lo8(a), lo8(b), lo8(c)), _mm256_fmadd_ps(hi8(a), hi8(b), hi8(c)));
#else
  return a * b + c;
#endif
}

// Lane masks for the blend loops. Portable: a vector of all-ones / all-zeros lanes (VI<V>),
// combined with bit operations. With AVX-512 (VL for the 8-lane groups) the same operations
// on mask registers, which saves the mask-to-vector moves and the blends GCC emits for the
// portable form. Both give the same lanes and values.
template <class V>
struct Masks {
  typedef VI<V> M;
  static M gt(V a, float b) { return a > b; }
  static M and_gt(M m, V a, float b) { return m & (a > b); }
  static M and_lt(M m, V a, float b) { return m & (a < b); }
  static M and_ge(M m, V a, float b) { return m & (a >= b); }
  static M and_le(M m, V a, float b) { return m & (a <= b); }
  static M in_range(VI<V> x, int lo, int hi) { return (x >= lo) & (x <= hi); }
  static M and_lt_i(M m, VI<V> a, VI<V> b) { return m & (a < b); }
  static M and_not(M m, M n) { return m & ~n; }
  static V zero_unless(M m, V a) { return sel<V>(m, a, splat<V>(0.f)); }
  static V pick(M m, V a, V b) { return sel<V>(m, a, b); }  // m ? a : b
  static bool any(M m) { return any_lane(m); }
  static int count(M m) { return -hsum(m); }
  static VI<V> inc(M m, VI<V> c) { return c - m; }  // +1 where m
  static void store_where(M m, int32_t* p, int32_t k) { vstorei(p, seli(m, splati<VI<V>>(k), vloadi<VI<V>>(p))); }
};
#if defined(__AVX512F__) && defined(__AVX512VL__)
template <>
struct Masks<vf16> {
  typedef __mmask16 M;
  static M gt(vf16 a, float b) { return _mm512_cmp_ps_mask(a, _mm512_set1_ps(b), _CMP_GT_OQ); }
  static M and_gt(M m, vf16 a, float b) { return _mm512_mask_cmp_ps_mask(m, a, _mm512_set1_ps(b), _CMP_GT_OQ); }
  static M and_lt(M m, vf16 a, float b) { return _mm512_mask_cmp_ps_mask(m, a, _mm512_set1_ps(b), _CMP_LT_OQ); }
  static M and_ge(M m, vf16 a, float b) { return _mm512_mask_cmp_ps_mask(m, a, _mm512_set1_ps(b), _CMP_GE_OQ); }
  static M and_le(M m, vf16 a, float b) { return _mm512_mask_cmp_ps_mask(m, a, _mm512_set1_ps(b), _CMP_LE_OQ); }
  static M and_lt_i(M m, vi16 a, vi16 b) { return _mm512_mask_cmplt_epi32_mask(m, (__m512i)a, (__m512i)b); }
  static M in_range(vi16 x, int lo, int hi) {
    return _mm512_mask_cmple_epi32_mask(_mm512_cmpge_epi32_mask((__m512i)x, _mm512_set1_epi32(lo)), (__m512i)x, _mm512_set1_epi32(hi));
  }
  static M and_not(M m, M n) { return _kandn_mask16(n, m); }
  static vf16 zero_unless(M m, vf16 a) { return _mm512_maskz_mov_ps(m, a); }
  static vf16 pick(M m, vf16 a, vf16 b) { return _mm512_mask_mov_ps(b, m, a); }
  static bool any(M m) { return m != 0; }
  static int count(M m) { return __builtin_popcount(m); }
  static vi16 inc(M m, vi16 c) { return (vi16)_mm512_mask_sub_epi32((__m512i)c, m, (__m512i)c, _mm512_set1_epi32(-1)); }
  static void store_where(M m, int32_t* p, int32_t k) { _mm512_mask_storeu_epi32(p, m, _mm512_set1_epi32(k)); }
};
template <>
struct Masks<vf> {
  typedef __mmask8 M;
  static M gt(vf a, float b) { return _mm256_cmp_ps_mask(a, _mm256_set1_ps(b), _CMP_GT_OQ); }
  static M and_gt(M m, vf a, float b) { return _mm256_mask_cmp_ps_mask(m, a, _mm256_set1_ps(b), _CMP_GT_OQ); }
  static M and_lt(M m, vf a, float b) { return _mm256_mask_cmp_ps_mask(m, a, _mm256_set1_ps(b), _CMP_LT_OQ); }
  static M and_ge(M m, vf a, float b) { return _mm256_mask_cmp_ps_mask(m, a, _mm256_set1_ps(b), _CMP_GE_OQ); }
  static M and_le(M m, vf a, float b) { return _mm256_mask_cmp_ps_mask(m, a, _mm256_set1_ps(b), _CMP_LE_OQ); }
  static M and_lt_i(M m, vi a, vi b) { return _mm256_mask_cmplt_epi32_mask(m, (__m256i)a, (__m256i)b); }
  static M in_range(vi x, int lo, int hi) {
    return _mm256_mask_cmple_epi32_mask(_mm256_cmpge_epi32_mask((__m256i)x, _mm256_set1_epi32(lo)), (__m256i)x, _mm256_set1_epi32(hi));
  }
  static M and_not(M m, M n) { return static_cast<M>(m & ~n); }
  static vf zero_unless(M m, vf a) { return _mm256_maskz_mov_ps(m, a); }
  static vf pick(M m, vf a, vf b) { return _mm256_mask_mov_ps(b, m, a); }
  static bool any(M m) { return m != 0; }
  static int count(M m) { return __builtin_popcount(m); }
  static vi inc(M m, vi c) { return (vi)_mm256_mask_sub_epi32((__m256i)c, m, (__m256i)c, _mm256_set1_epi32(-1)); }
  static void store_where(M m, int32_t* p, int32_t k) { _mm256_mask_storeu_epi32(p, m, _mm256_set1_epi32(k)); }
};
#endif

// a > b ? a : b lane-wise (exactly what maxps computes).
inline vf vmax(vf a, vf b) {
#if defined(__AVX__)
  return _mm256_max_ps(a, b);
#else
  return sel<vf>(a > b, a, b);
#endif
}
inline vf16 vmax(vf16 a, vf16 b) {
#if defined(__AVX512F__)
  return _mm512_max_ps(a, b);
#else
  return join8(vmax(lo8(a), lo8(b)), vmax(hi8(a), hi8(b)));
#endif
}

// 2^t for -126 < t <= 1: t = n + f with n = rint(t), |f| <= 1/2, 2^f by a degree-6 minimax
// polynomial (relative error 2e-9 in exact arithmetic; with float32 Horner steps at most
// 0.93 ulp on [-1/2, 1/2]; benchmarks/tools/fit_exp2.py fits and checks them)
// and the product with 2^n exact. AVX-512 computes f in one instruction (vreduceps) and
// applies 2^n with vscalefps; both give exactly what the portable version computes (so the
// AVX2 and AVX-512 builds give the same G for the same t; without FMA, vfma rounds twice).
template <class VF>
inline VF vexp2_poly(VF f) {
  VF p = vfma(splat<VF>(1.535336196e-04f), f, splat<VF>(1.339887502e-03f));
  p = vfma(p, f, splat<VF>(9.618436918e-03f));
  p = vfma(p, f, splat<VF>(5.550332367e-02f));
  p = vfma(p, f, splat<VF>(2.402264774e-01f));
  p = vfma(p, f, splat<VF>(6.931471825e-01f));
  return vfma(p, f, splat<VF>(1.f));
}
template <class VF>
inline VF vexp2(VF t) {
#if defined(__AVX512DQ__) && defined(__AVX512VL__)
  if constexpr (sizeof(VF) == 64) {
    const __m512 f = _mm512_reduce_ps(t, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    return _mm512_scalef_ps(vexp2_poly<VF>(f), t - (VF)f);
  } else {
    const __m256 f = _mm256_reduce_ps(t, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    return _mm256_scalef_ps(vexp2_poly<VF>(f), t - (VF)f);
  }
#else
  const VF magic = splat<VF>(12582912.f);  // 1.5 * 2^23: t + magic rounds t to an integer
  const VF n = (t + magic) - magic;
  const VI<VF> bits = (simd::to_int(n) + 127) << 23;
  return vexp2_poly<VF>(t - n) * (VF)bits;  // same-size vector cast: a bit cast
#endif
}

// The compositing loops work in the base-2 exponent t = -m log2(e) / 2, so that G = 2^t:
// the per-Gaussian constants fold the factor into the conic once, and the exp is the
// cheap base-2 one. -m/2 log2(e): a, b, c below are conic entries times it.
constexpr float kHalfLog2e = -0.72134752044448170f;  // -log2(e) / 2

// rgb of 16 consecutive pixels, interleaved: dst[3 i + c] = (r, g, b)[c][i].
inline void store_rgb16(float* dst, vf16 r, vf16 g, vf16 b) {
#if defined(__AVX512F__)
  // Each output vector takes its r and g lanes in one permute and its b lanes in a second.
  static const __m512i rg[3] = {
      _mm512_setr_epi32(0, 16, 0, 1, 17, 0, 2, 18, 0, 3, 19, 0, 4, 20, 0, 5),
      _mm512_setr_epi32(21, 0, 6, 22, 0, 7, 23, 0, 8, 24, 0, 9, 25, 0, 10, 26),
      _mm512_setr_epi32(0, 11, 27, 0, 12, 28, 0, 13, 29, 0, 14, 30, 0, 15, 31, 0)};
  static const __m512i pb[3] = {
      _mm512_setr_epi32(0, 1, 16, 3, 4, 17, 6, 7, 18, 9, 10, 19, 12, 13, 20, 15),
      _mm512_setr_epi32(0, 21, 2, 3, 22, 5, 6, 23, 8, 9, 24, 11, 12, 25, 14, 15),
      _mm512_setr_epi32(26, 1, 2, 27, 4, 5, 28, 7, 8, 29, 10, 11, 30, 13, 14, 31)};
  for (int k = 0; k < 3; ++k)
    _mm512_storeu_ps(dst + 16 * k, _mm512_permutex2var_ps(_mm512_permutex2var_ps(r, rg[k], g), pb[k], b));
#else
  for (int i = 0; i < kTile; ++i) {
    dst[3 * i] = r[i];
    dst[3 * i + 1] = g[i];
    dst[3 * i + 2] = b[i];
  }
#endif
}

// Per-Gaussian constants of the lane loop: the centre's u, the scaled conic (t = ta dx^2 +
// tb dx dy + tc dy^2), the 3-sigma cut and the exp argument cap in t (tcut, tcap), opacity and
// the alpha limits.
struct GaussLanes {
  float u, ta, tb, tc, tcut, tcap, op, amin, amax;
};

inline GaussLanes gauss_lanes(const float* P, float s2cut, float mcap, float amin, float amax) {
  // Only lanes with m <= sigma^2 are used, so m is capped at mcap = min(sigma^2, 174): that
  // keeps the exponent in range and, more to the point, keeps G and alpha of the unused
  // lanes (rectangle corners, columns outside the rectangle) far from the float32 denormal
  // range, where every multiply costs a microcode assist.
  return GaussLanes{P[0], kHalfLog2e * P[2], 2.f * kHalfLog2e * P[3], kHalfLog2e * P[4],
                    kHalfLog2e * s2cut, kHalfLog2e * mcap, P[6], amin, amax};
}

template <class VF>
struct LaneEval {
  VF G, raw, al;
  typename Masks<VF>::M ok;  // inside the rectangle, within sigma_extent, alpha >= alpha_min
};

// Column terms of pixels xb..xb+L-1 (tile-local) of any row: dx, the row-independent parts
// of t (ta dx^2 and tb dx) and "inside the rectangle's column range". Computed once per entry.
template <class VF>
struct ColLanes {
  VF dx, dx2, tA, tB;
  typename Masks<VF>::M in;
};

template <class VF>
inline ColLanes<VF> col_lanes(const GaussLanes& gl, int x0, int xb, int rx0, int rx1) {
  ColLanes<VF> c;
  const VI<VF> xi = splati<VI<VF>>(xb) + lane_index<VI<VF>>();
  c.dx = (splat<VF>(static_cast<float>(x0 + xb)) + lane_index<VF>()) + 0.5f - gl.u;
  c.dx2 = c.dx * c.dx;
  c.tA = gl.ta * c.dx2;
  c.tB = gl.tb * c.dx;
  c.in = Masks<VF>::in_range(xi, rx0, rx1);
  return c;
}

// raw = o G and alpha = min(raw, alpha_max): eval_t and the backward, which keeps only G
// from its first pass, compute them with this one expression.
template <class VF>
inline void alpha_from_G(const GaussLanes& gl, LaneEval<VF>& e) {
  e.raw = gl.op * e.G;
  e.al = vmin(splat<VF>(gl.amax), e.raw);
}

// One row of lanes given its exponent t.
template <class VF>
inline LaneEval<VF> eval_t(const GaussLanes& gl, const ColLanes<VF>& c, VF t) {
  LaneEval<VF> e;
  e.G = vexp2(vmax(t, splat<VF>(gl.tcap)));
  alpha_from_G(gl, e);
  e.ok = Masks<VF>::and_ge(Masks<VF>::and_ge(c.in, t, gl.tcut), e.al, gl.amin);
  return e;
}

double now_ms() {
  using clk = std::chrono::steady_clock;
  return std::chrono::duration<double, std::milli>(clk::now().time_since_epoch()).count();
}

struct Tile {
  int x0, y0, w, h;
};

inline Tile tile_of(int t, int ntx, int width, int height) {
  Tile tl;
  tl.x0 = (t % ntx) * kTile;
  tl.y0 = (t / ntx) * kTile;
  tl.w = std::min(kTile, width - tl.x0);
  tl.h = std::min(kTile, height - tl.y0);
  return tl;
}

// The order in which the parallel tile loops hand out tiles: the image's tiles in as many
// contiguous bands as threads, iteration i taking the next tile of band i % bands. Threads
// still claim one iteration at a time (no load imbalance), but the tiles running at the same
// moment lie a band apart instead of side by side: neighbouring tiles share output
// cache-line pairs (a 16-pixel row of depth or alpha is one 64-byte line; the L2's
// adjacent-line prefetch works on 128 bytes), which would move between the cores. (Not
// OpenMP's guided schedule: its first chunk is half the image, so a view with all its
// content in one half would run on one thread.)
struct TileOrder {
  int bands, len;
  int iterations() const { return bands * len; }
  int tile(int i) const { return (i % bands) * len + i / bands; }  // >= ntiles: no tile
};

inline TileOrder tile_order(int ntiles, int threads) {
  const int b = std::max(1, std::min(threads, ntiles));
  return TileOrder{b, (ntiles + b - 1) / b};
}

// fn(std::integral_constant<int, n>) for n = 1..8: the feature passes keep n vectors of 16
// channels in registers, so n must be a compile-time constant.
template <class Fn>
inline void with_vectors(int n, Fn&& fn) {
  switch (n) {
    case 1: fn(std::integral_constant<int, 1>{}); break;
    case 2: fn(std::integral_constant<int, 2>{}); break;
    case 3: fn(std::integral_constant<int, 3>{}); break;
    case 4: fn(std::integral_constant<int, 4>{}); break;
    case 5: fn(std::integral_constant<int, 5>{}); break;
    case 6: fn(std::integral_constant<int, 6>{}); break;
    case 7: fn(std::integral_constant<int, 7>{}); break;
    default: fn(std::integral_constant<int, 8>{}); break;
  }
}

// The first n (1..16) floats at p as a vector (zero above), and the first n lanes of v
// stored to p: neither touches memory past p + n (a masked load/store with AVX-512; a
// memcpy call per pixel, its size unknown at compile time, cost more than the FMAs).
inline vf16 load_first(const float* p, int n) {
  if (n == kTile) return vload<vf16>(p);
#if defined(__AVX512F__)
  return (vf16)_mm512_maskz_loadu_ps(static_cast<__mmask16>((1u << n) - 1u), p);
#else
  float v[kTile] = {};
  for (int i = 0; i < n; ++i) v[i] = p[i];
  return vload<vf16>(v);
#endif
}
inline void store_first(float* p, vf16 v, int n) {
  if (n == kTile) return vstore(p, v);
#if defined(__AVX512F__)
  _mm512_mask_storeu_ps(p, static_cast<__mmask16>((1u << n) - 1u), (__m512)v);
#else
  for (int i = 0; i < n; ++i) p[i] = v[i];
#endif
}

// The forward's feature sums for f > kDirectFeatMax, pixel by pixel over its list (lstart[i] ..
// lcur[i]: Gaussians and weights in tile-list order): up to 8 vectors of 16 channels per
// pass in registers, one chain per vector, the direct blend's sums in its order but fused
// (one rounding per term, and one FMA instead of a multiply and an add on each chain's
// critical path); the partial last vector is loaded and stored without reading or writing
// past channel f.
void list_sums(const Tile& tl, const int32_t* lstart, const int32_t* lcur, const Raster::FeatLists& fl,
               const float* features, int64_t f, int W, float* feat) {
  for (int64_t c0 = 0; c0 < f; c0 += 8 * kTile) {
    const int64_t fc = std::min<int64_t>(8 * kTile, f - c0);
    const int nv = static_cast<int>((fc + kTile - 1) / kTile);
    const int last = static_cast<int>(fc - kTile * (nv - 1));
    auto pass = [&](auto nv_c) {
      constexpr int nsl = decltype(nv_c)::value;
      for (int y = 0; y < tl.h; ++y)
        for (int x = 0; x < tl.w; ++x) {
          const int i = y * kTile + x;
          vf16 acc[nsl];
          for (int j = 0; j < nsl; ++j) acc[j] = splat<vf16>(0.f);
          for (int32_t q = lstart[i]; q < lcur[i]; ++q) {
            const float w = fl.w[q];
            const float* r = features + static_cast<size_t>(fl.g[q]) * f + c0;
            const vf16 wv = splat<vf16>(w);
            for (int j = 0; j + 1 < nsl; ++j) acc[j] = vfma(wv, vload<vf16>(r + kTile * j), acc[j]);
            acc[nsl - 1] = vfma(wv, load_first(r + kTile * (nsl - 1), last), acc[nsl - 1]);
          }
          float* dst = feat + (static_cast<size_t>(tl.y0 + y) * W + tl.x0 + x) * f + c0;
          for (int j = 0; j + 1 < nsl; ++j) vstore(dst + kTile * j, acc[j]);
          store_first(dst + kTile * (nsl - 1), acc[nsl - 1], last);
        }
    };
    with_vectors(nv, pass);
  }
}

// Rectangle of Gaussian g inside tile tl, in tile-local inclusive coordinates.
struct Rect {
  int x0, y0, x1, y1;
};

// The first pass of the compositing loops: alpha and its tests on every row of an entry's
// rectangle (tile-local rows rc.y0..rc.y1 of the tile starting at image row tile_y0), each
// handed to store(y, e). Forward and backward both run it, so their skip decisions agree by
// construction. dy steps by 1 per row (exact for the usual pixel coordinates, and the same
// sequence in every pass); t = ta dx^2 + dy (tb dx + tc dy).
template <class VF, class Store>
inline void eval_rows(const GaussLanes& gl, const ColLanes<VF>& c, const Rect& rc, int tile_y0, float v,
                      Store&& store) {
  VF dy = splat<VF>(static_cast<float>(tile_y0 + rc.y0) + 0.5f - v);
  const VF tc = splat<VF>(gl.tc);
  for (int y = rc.y0; y <= rc.y1; ++y) {
    store(y, eval_t(gl, c, vfma(vfma(tc, dy, c.tB), dy, c.tA)));
    dy += 1.f;
  }
}

inline Rect rect_in(const int32_t* bb, const Tile& tl) {
  Rect r;
  r.x0 = std::max(bb[0], tl.x0) - tl.x0;
  r.y0 = std::max(bb[1], tl.y0) - tl.y0;
  r.x1 = std::min(bb[2], tl.x0 + tl.w - 1) - tl.x0;
  r.y1 = std::min(bb[3], tl.y0 + tl.h - 1) - tl.y0;
  return r;
}

// Stable LSD radix sort of indices by non-negative float keys (ties keep index order): three
// 11-bit digits, all histograms from one pass. Scratch vectors keep their capacity between
// calls (the Raster objects are reused by the Python side).
void sort_by_depth(const std::vector<float>& key, std::vector<int32_t>& idx,
                   std::vector<int32_t>& tmp, std::vector<uint32_t>& k,
                   std::vector<uint32_t>& ktmp) {
  const size_t m = idx.size();
  tmp.resize(m);
  k.resize(m);
  ktmp.resize(m);
  constexpr int kBits = 11, kBuckets = 1 << kBits;
  std::vector<uint32_t> count(3 * kBuckets, 0);
  for (size_t i = 0; i < m; ++i) {
    uint32_t b;
    std::memcpy(&b, &key[idx[i]], 4);
    k[i] = b;
    count[b & (kBuckets - 1)]++;
    count[kBuckets + ((b >> kBits) & (kBuckets - 1))]++;
    count[2 * kBuckets + (b >> (2 * kBits))]++;
  }
  for (int d = 0; d < 3; ++d) {
    uint32_t* c = count.data() + d * kBuckets;
    uint32_t sum = 0;
    for (int b = 0; b < kBuckets; ++b) {
      const uint32_t x = c[b];
      c[b] = sum;
      sum += x;
    }
    if (m == 0) break;
    // All keys in one bucket of this digit (the exponent byte of depths in [1, 2) m, say):
    // the pass would be the identity.
    const uint32_t b0 = (k[0] >> (d * kBits)) & (kBuckets - 1);
    if ((b0 + 1 < static_cast<uint32_t>(kBuckets) ? c[b0 + 1] : sum) - c[b0] == m) continue;
    for (size_t i = 0; i < m; ++i) {
      const uint32_t pos = c[(k[i] >> (d * kBits)) & (kBuckets - 1)]++;
      tmp[pos] = idx[i];
      ktmp[pos] = k[i];
    }
    idx.swap(tmp);
    k.swap(ktmp);
  }
}

// ---- pose delta: W = se3_exp(xi) @ W0 in double, with the Jacobian of se3_exp -----------
// Forward-mode dual numbers over the 6 twist components; the formula (branches included) is
// gsffkit.engine.lie.se3_exp's, so the gradient is the one autograd gives for it there.
struct Dual {
  double v;
  double d[6];
};
inline Dual dconst(double v) { Dual r{v, {0, 0, 0, 0, 0, 0}}; return r; }
inline Dual operator+(const Dual& a, const Dual& b) {
  Dual r{a.v + b.v, {}}; for (int k = 0; k < 6; ++k) r.d[k] = a.d[k] + b.d[k]; return r;
}
inline Dual operator-(const Dual& a, const Dual& b) {
  Dual r{a.v - b.v, {}}; for (int k = 0; k < 6; ++k) r.d[k] = a.d[k] - b.d[k]; return r;
}
inline Dual operator*(const Dual& a, const Dual& b) {
  Dual r{a.v * b.v, {}}; for (int k = 0; k < 6; ++k) r.d[k] = a.d[k] * b.v + a.v * b.d[k]; return r;
}
inline Dual operator/(const Dual& a, const Dual& b) {
  Dual r{a.v / b.v, {}};
  for (int k = 0; k < 6; ++k) r.d[k] = (a.d[k] * b.v - a.v * b.d[k]) / (b.v * b.v);
  return r;
}
inline Dual dmap(const Dual& a, double f, double df) {
  Dual r{f, {}}; for (int k = 0; k < 6; ++k) r.d[k] = df * a.d[k]; return r;
}
inline Dual dsqrt(const Dual& a) { const double s = std::sqrt(a.v); return dmap(a, s, 0.5 / s); }
inline Dual dsin(const Dual& a) { return dmap(a, std::sin(a.v), std::cos(a.v)); }
inline Dual dcos(const Dual& a) { return dmap(a, std::cos(a.v), -std::sin(a.v)); }

// E [4x4 row major] = se3_exp(xi) and J[k][16] = dE/dxi_k.
void se3_exp_jac(const double* xi, double* E, double (*J)[16]) {
  Dual x[6];
  for (int k = 0; k < 6; ++k) {
    x[k] = dconst(xi[k]);
    x[k].d[k] = 1.0;
  }
  const Dual* rho = x;
  const Dual* th = x + 3;
  const Dual angle2 = th[0] * th[0] + th[1] * th[1] + th[2] * th[2];
  const bool small = angle2.v < 1e-8;
  const Dual one = dconst(1.0);
  const Dual a2s = small ? one : angle2;
  const Dual angle = dsqrt(a2s);
  Dual a, b, c;
  if (small) {
    a = one - angle2 / dconst(6.0);
    b = dconst(0.5) - angle2 / dconst(24.0);
    c = dconst(1.0 / 6.0) - angle2 / dconst(120.0);
  } else {
    a = dsin(angle) / angle;
    b = (one - dcos(angle)) / a2s;
    c = (angle - dsin(angle)) / (a2s * angle);
  }
  // K = skew(theta); K2 = K @ K
  const Dual z = dconst(0.0);
  const Dual K[3][3] = {{z, z - th[2], th[1]}, {th[2], z, z - th[0]}, {z - th[1], th[0], z}};
  Dual K2[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) K2[i][j] = K[i][0] * K[0][j] + K[i][1] * K[1][j] + K[i][2] * K[2][j];
  Dual R[3][3], V[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      const Dual eye = dconst(i == j ? 1.0 : 0.0);
      R[i][j] = eye + a * K[i][j] + b * K2[i][j];
      V[i][j] = eye + b * K[i][j] + c * K2[i][j];
    }
  Dual out[16];
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) out[4 * i + j] = R[i][j];
    out[4 * i + 3] = V[i][0] * rho[0] + V[i][1] * rho[1] + V[i][2] * rho[2];
  }
  for (int j = 0; j < 4; ++j) out[12 + j] = dconst(j == 3 ? 1.0 : 0.0);
  for (int e = 0; e < 16; ++e) {
    E[e] = out[e].v;
    for (int k = 0; k < 6; ++k) J[k][e] = out[e].d[k];
  }
}

struct ProjScalars {
  float x, y, z, s2, tx, ty, clamp_x, clamp_y, cxx, cxy, cyy;
};

inline ProjScalars project_one(const Params& p, const float* W, const float* m, float ls) {
  ProjScalars q;
  q.x = W[0] * m[0] + W[1] * m[1] + W[2] * m[2] + W[3];
  q.y = W[4] * m[0] + W[5] * m[1] + W[6] * m[2] + W[7];
  q.z = W[8] * m[0] + W[9] * m[1] + W[10] * m[2] + W[11];
  const float wi = static_cast<float>(p.width), hi = static_cast<float>(p.height);
  const float lim_xp = (wi - p.cx) / p.fx + 0.3f * (0.5f * wi / p.fx);
  const float lim_xn = p.cx / p.fx + 0.3f * (0.5f * wi / p.fx);
  const float lim_yp = (hi - p.cy) / p.fy + 0.3f * (0.5f * hi / p.fy);
  const float lim_yn = p.cy / p.fy + 0.3f * (0.5f * hi / p.fy);
  const float inv_z = 1.f / q.z;
  const float rx = q.x * inv_z, ry = q.y * inv_z;
  q.tx = std::min(std::max(rx, -lim_xn), lim_xp);
  q.ty = std::min(std::max(ry, -lim_yn), lim_yp);
  q.clamp_x = (rx >= -lim_xn && rx <= lim_xp) ? 1.f : 0.f;  // clamp passes the gradient
  q.clamp_y = (ry >= -lim_yn && ry <= lim_yp) ? 1.f : 0.f;
  q.s2 = std::exp(2.f * ls);
  const float k = q.s2 * inv_z * inv_z;
  q.cxx = k * (p.fx * p.fx) * (1.f + q.tx * q.tx) + p.eps2d;
  q.cxy = k * (p.fx * p.fy) * (q.tx * q.ty);
  q.cyy = k * (p.fy * p.fy) * (1.f + q.ty * q.ty) + p.eps2d;
  return q;
}

}  // namespace

void Raster::forward(const Params& params, int64_t n_, int64_t f_, const float* means,
                     const float* log_scales, const float* opacity_logits, const float* colors,
                     const float* features, const float* w2c0, const double* pose_delta,
                     float* rgb, float* depth,
                     float* alpha, float* feat, uint8_t* visible, int32_t* touched,
                     int32_t* radii, bool save_w) {
  p = params;
  // Effective pose W = se3_exp(pose_delta) @ W0 (in double; W0 itself without a delta).
  has_pose = pose_delta != nullptr;
  for (int e = 0; e < 16; ++e) w0[e] = w2c0[e];
  if (has_pose) {
    se3_exp_jac(pose_delta, pose_E, pose_J);
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) {
        double acc = 0;
        for (int k = 0; k < 4; ++k) acc += pose_E[4 * i + k] * static_cast<double>(w2c0[4 * k + j]);
        w_eff[4 * i + j] = static_cast<float>(acc);
      }
  } else {
    for (int e = 0; e < 16; ++e) w_eff[e] = w2c0[e];
  }
  const float* w2c = w_eff;
  n = n_;
  f = feat ? f_ : 0;  // feat, not features: with no Gaussians features may be null, feat still needs writing
  saved_w = save_w && f > 0;
  const int W = p.width, H = p.height;
  ntx = (W + kTile - 1) / kTile;
  nty = (H + kTile - 1) / kTile;
  const int ntiles = ntx * nty;
  const int nth = std::max(1, p.threads);

  // ---- projection ----------------------------------------------------------------------
  double t0 = now_ms();
  // No zero fill: only the entries of projected Gaussians are read later.
  proj.resize(static_cast<size_t>(n) * kProj);
  bbox.resize(static_cast<size_t>(n) * 4);
  ntiles_g.resize(n);
  zkey.resize(n);
  const float wi = static_cast<float>(W), hi = static_cast<float>(H);
  const int nth_short = short_loop_threads(nth);  // also for the tile loop below
#pragma omp parallel for schedule(static) num_threads(nth_short) if (n >= kParallelMinProject && nth_short > 1)
  for (int64_t i = 0; i < n; ++i) {
    radii[i] = 0;
    ntiles_g[i] = 0;
    ProjScalars q = project_one(p, w2c, means + 3 * i, log_scales[i]);
    if (!(q.z >= p.near_plane && q.z <= p.far_plane)) continue;
    const float det = q.cxx * q.cyy - q.cxy * q.cxy;
    const float hd = 0.5f * (q.cxx - q.cyy);
    const float lam = 0.5f * (q.cxx + q.cyy) + std::sqrt(hd * hd + q.cxy * q.cxy);
    float r = std::ceil(p.sigma * std::sqrt(lam));
    const float u = p.fx * q.x / q.z + p.cx;
    const float v = p.fy * q.y / q.z + p.cy;
    if (!(std::isfinite(det) && det > 0.f && std::isfinite(r) && std::isfinite(u) &&
          std::isfinite(v)))
      continue;
    r = std::min(r, kRadiusCap);
    if (!(u + r > 0.f && u - r < wi && v + r > 0.f && v - r < hi)) continue;
    radii[i] = static_cast<int32_t>(r);
    float* P = proj.data() + i * kProj;
    P[0] = u;
    P[1] = v;
    P[2] = q.cyy / det;
    P[3] = -q.cxy / det;
    P[4] = q.cxx / det;
    P[5] = q.z;
    P[6] = 1.f / (1.f + std::exp(-opacity_logits[i]));
    P[7] = colors[3 * i];
    P[8] = colors[3 * i + 1];
    P[9] = colors[3 * i + 2];
    // Pixel rectangle holding every centre with m <= sigma^2 (extent sigma*sqrt(cov_xx)),
    // padded a little against rounding; the m test itself decides.
    const float ex = p.sigma * std::sqrt(q.cxx) * 1.001f + 0.01f;
    const float ey = p.sigma * std::sqrt(q.cyy) * 1.001f + 0.01f;
    const float fx0 = std::ceil(u - ex - 0.5f), fx1 = std::floor(u + ex - 0.5f);
    const float fy0 = std::ceil(v - ey - 0.5f), fy1 = std::floor(v + ey - 0.5f);
    const int px0 = static_cast<int>(std::max(fx0, 0.f));
    const int px1 = static_cast<int>(std::min(fx1, wi - 1.f));
    const int py0 = static_cast<int>(std::max(fy0, 0.f));
    const int py1 = static_cast<int>(std::min(fy1, hi - 1.f));
    int32_t* bb = bbox.data() + 4 * i;
    bb[0] = px0;
    bb[1] = py0;
    bb[2] = px1;
    bb[3] = py1;
    if (px1 < px0 || py1 < py0) continue;
    ntiles_g[i] = (px1 / kTile - px0 / kTile + 1) * (py1 / kTile - py0 / kTile + 1);
    zkey[i] = q.z;
  }

  // ---- binning: depth sort, per-tile lists in depth order --------------------------------
  double t1 = now_ms();
  ms_project = t1 - t0;
  order.clear();
  for (int64_t i = 0; i < n; ++i)
    if (ntiles_g[i] > 0) order.push_back(static_cast<int32_t>(i));
  sort_by_depth(zkey, order, sort_tmp, sort_k, sort_ktmp);
  g_eoff.resize(n + 1);
  g_eoff[0] = 0;
  for (int64_t i = 0; i < n; ++i) g_eoff[i + 1] = g_eoff[i] + ntiles_g[i];
  const int64_t E = g_eoff[n];
  // Per-tile counts and the depth-ordered scatter. A Gaussian of a SLAM map covers at most
  // 2x2 tiles: that case is done without loops (its data-dependent trip counts mispredicted
  // on every Gaussian), writing the slots of absent tiles to a dummy entry at index E.
  tile_off.assign(ntiles + 1, 0);
  for (int64_t i = 0; i < n; ++i) {
    if (ntiles_g[i] == 0) continue;
    const int32_t* bb = bbox.data() + 4 * i;
    const int tx0 = bb[0] / kTile, tx1 = bb[2] / kTile, ty0 = bb[1] / kTile, ty1 = bb[3] / kTile;
    if (tx1 - tx0 <= 1 && ty1 - ty0 <= 1) {
      const int dx = tx1 - tx0, dy = ty1 - ty0;
      int32_t* c = tile_off.data() + ty0 * ntx + tx0 + 1;
      c[0] += 1;
      c[dx] += dx;
      c[dy * ntx] += dy;
      c[dy * ntx + dx] += dx & dy;
    } else {
      for (int ty = ty0; ty <= ty1; ++ty)
        for (int tx = tx0; tx <= tx1; ++tx) tile_off[ty * ntx + tx + 1]++;
    }
  }
  for (int t = 0; t < ntiles; ++t) tile_off[t + 1] += tile_off[t];
  tile_g.resize(E + 1);
  tile_e.resize(E + 1);
  e_pos.resize(E + 1);
  // Candidate pairs: the tiles partition each rectangle, so this is the sum of their areas.
  int64_t area_sum = 0;
  for (int32_t g : order) {
    const int32_t* bb = bbox.data() + 4 * g;
    area_sum += static_cast<int64_t>(bb[2] - bb[0] + 1) * (bb[3] - bb[1] + 1);
  }
  cursor.assign(tile_off.begin(), tile_off.end() - 1);
  for (int32_t g : order) {
    const int32_t* bb = bbox.data() + 4 * g;
    const int32_t e0 = g_eoff[g];
    const int tx0 = bb[0] / kTile, tx1 = bb[2] / kTile, ty0 = bb[1] / kTile, ty1 = bb[3] / kTile;
    if (tx1 - tx0 <= 1 && ty1 - ty0 <= 1) {
      const int dx = tx1 - tx0, dy = ty1 - ty0, nx = dx + 1;
      const int t0 = ty0 * ntx + tx0;
      const int tj[4] = {t0, t0 + dx, t0 + dy * ntx, t0 + dy * ntx + dx};
      const int ej[4] = {0, 1, nx, nx + 1};
      const int vj[4] = {1, dx, dy, dx & dy};
      for (int j = 0; j < 4; ++j) {
        const int32_t c = cursor[tj[j]];
        cursor[tj[j]] = c + vj[j];
        const int32_t pos = vj[j] ? c : static_cast<int32_t>(E);
        const int32_t e = vj[j] ? e0 + ej[j] : static_cast<int32_t>(E);
        tile_g[pos] = g;
        tile_e[pos] = e;
        e_pos[e] = pos;
      }
    } else {
      int32_t e = e0;
      for (int ty = ty0; ty <= ty1; ++ty)
        for (int tx = tx0; tx <= tx1; ++tx, ++e) {
          const int t = ty * ntx + tx;
          const int32_t pos = cursor[t]++;
          tile_g[pos] = g;
          tile_e[pos] = e;
          e_pos[e] = pos;
        }
    }
  }
  tile_g.resize(E);
  tile_e.resize(E);
  e_pos.resize(E);
  // Offsets of the saved blend weights for the feature backward, in tile-list order (the
  // order both passes walk them: in entry order the writes would scatter over a buffer of
  // megabytes, a cache miss per entry). Not zero filled: an entry's weights are written
  // where it is blended somewhere (k_count > 0) and only those are read.
  e_woff.assign(saved_w ? E + 1 : 0, 0);
  if (saved_w) {
    for (int t = 0; t < ntiles; ++t) {
      const Tile tl = tile_of(t, ntx, W, H);
      for (int32_t k = tile_off[t]; k < tile_off[t + 1]; ++k) {
        const Rect rc = rect_in(bbox.data() + 4 * tile_g[k], tl);
        e_woff[k + 1] = e_woff[k] + static_cast<int64_t>(rc.x1 - rc.x0 + 1) * (rc.y1 - rc.y0 + 1);
      }
    }
  }
  pairs = area_sum;
  if (saved_w) wbuf.resize(static_cast<size_t>(e_woff[E]));
  else wbuf.clear();

  // ---- compositing -----------------------------------------------------------------------
  double t2 = now_ms();
  ms_bin = t2 - t1;
  // Not zero filled (a serial fill would add serial time to the parallel phase): the tile
  // loop writes every entry's count (zero for those after a tile's last active pixel
  // stopped) and every pixel of t_final and stop_at.
  k_count.resize(E);
  k_vis.resize(E);
  t_final.resize(static_cast<size_t>(W) * H);
  stop_at.resize(static_cast<size_t>(W) * H);
  tile_kmax.resize(ntiles);
  const float s2cut = p.sigma * p.sigma;
  const float mcap = std::min(s2cut, 174.f);
  const float amin = p.alpha_min, amax = p.alpha_max, tmin = p.t_min;
  const float bg0 = p.bg[0], bg1 = p.bg[1], bg2 = p.bg[2];
  int64_t lane_sum = 0;
  // Feature scratch per thread: the [16 x 16, f] tile of sums up to kDirectFeatMax
  // channels, the per-pixel lists for wider features (see feature_blend).
  const bool direct_feat = f > 0 && f <= kDirectFeatMax;
  if (direct_feat) feat_scratch.resize(static_cast<size_t>(nth_short) * kTile * kTile * f);
  if (f > kDirectFeatMax && feat_lists.size() < static_cast<size_t>(nth_short)) feat_lists.resize(nth_short);
  const TileOrder torder = tile_order(ntiles, nth_short);
#pragma omp parallel for schedule(dynamic, 1) num_threads(nth_short) reduction(+ : lane_sum)
  for (int it = 0; it < torder.iterations(); ++it) {
    const int t = torder.tile(it);
    if (t >= ntiles) continue;
    const Tile tl = tile_of(t, ntx, W, H);
    alignas(64) float T[kTile * kTile], Cr[kTile * kTile], Cg[kTile * kTile],
        Cb[kTile * kTile], Cd[kTile * kTile], wl[kTile * kTile];
    // T is the transmittance of an active pixel (>= t_min > 0) and exactly 0 for a pixel
    // that stopped or lies outside the image, so those take no part in any later blend
    // (alpha * 0 and T * (1 - alpha) are 0) without a mask. Tst keeps a stopped pixel's
    // transmittance and stk the tile-list index at which it stopped (the first Gaussian not
    // blended for lack of transmittance), INT32_MAX if it never did; both are written only
    // in the rare rows where a pixel stops. The backward masks with k < stk, which is what
    // "k <= the last blended index" says too: between that index and the stop nothing
    // passed the alpha tests.
    alignas(64) float Tst[kTile * kTile];
    alignas(64) int32_t stk[kTile * kTile];
    const int32_t s = tile_off[t], e_end = tile_off[t + 1];
    int nact = 0;
    int32_t kmax = s - 1;  // last entry blended at some pixel of the tile
    {
      const vi16 in_x = lane_index<vi16>() < tl.w;
      for (int y = 0; y < kTile; ++y) {
        const vi16 in = y < tl.h ? in_x : splati<vi16>(0);
        vstore(T + y * kTile, sel<vf16>(in, splat<vf16>(1.f), splat<vf16>(0.f)));
        for (float* a : {Cr, Cg, Cb, Cd, wl}) vstore(a + y * kTile, splat<vf16>(0.f));
        vstorei(stk + y * kTile, splati<vi16>(std::numeric_limits<int32_t>::max()));
      }
      nact = tl.w * tl.h;
    }
    // Software-pipelined over the tile list: alpha of entry k + 1 is computed before the
    // blend of entry k, so that its long dependency chains (the exponent, the polynomial,
    // the tests) run under the previous entry's blend instead of in front of the blend
    // that waits on them. A lane that fails a test gets alpha 0, so the blend needs no
    // second array: alpha >= alpha_min > 0 wherever the tests pass.
    struct Staged {
      int32_t k, g;
      Rect rc;
    };
    alignas(64) float alb[2][kTile * kTile];
    auto stage_alpha = [&](int32_t k, float* buf) __attribute__((always_inline)) {
      // The Gaussians of a tile list are scattered over proj and bbox: fetch a few entries
      // ahead (each entry's rows take long enough to hide the miss); with features up to
      // kDirectFeatMax channels their row too (otherwise the blend waits on it).
      if (k + kPrefetch < e_end) {
        const int32_t gp = tile_g[k + kPrefetch];
        __builtin_prefetch(proj.data() + static_cast<size_t>(gp) * kProj);
        __builtin_prefetch(bbox.data() + 4 * static_cast<size_t>(gp));
        if (direct_feat)
          for (int64_t c = 0; c < f; c += kTile) __builtin_prefetch(features + static_cast<size_t>(gp) * f + c);
      }
      Staged st{k, tile_g[k], {}};
      const float* P = proj.data() + static_cast<size_t>(st.g) * kProj;
      st.rc = rect_in(bbox.data() + 4 * st.g, tl);
      const GaussLanes gl = gauss_lanes(P, s2cut, mcap, amin, amax);
      // Whole 16-pixel tile rows whatever the rectangle's width (see kLanes). Every lane
      // computes the same operations at either width, so the passes still agree bit for bit.
      eval_rows(gl, col_lanes<vf16>(gl, tl.x0, 0, st.rc.x0, st.rc.x1), st.rc, tl.y0, P[1],
                [&](int y, const LaneEval<vf16>& e) __attribute__((always_inline)) {
                  vstore(buf + y * kTile, Masks<vf16>::zero_unless(e.ok, e.al));
                });
      return st;
    };
    // The blend of a staged entry, front to back; returns its blended-pixel count.
    auto stage_blend = [&](const Staged& st, const float* buf, auto keep_w) __attribute__((always_inline)) {
      const float* P = proj.data() + static_cast<size_t>(st.g) * kProj;
      const float z = P[5], cr = P[7], cg = P[8], cbl = P[9];
      const Rect& rc = st.rc;
      int cnt = 0, vis = 0, stops = 0;
      typedef vf16 V;
      typedef Masks<V> K;
      VI<V> vcnt = splati<VI<V>>(0), vvis = splati<VI<V>>(0);
      // Blended, speculatively, wherever alpha * T > 0, i.e. the tests passed at an active
      // pixel; the rare rows where some pixel stops (T (1 - alpha) < t_min: that Gaussian
      // is not blended there) are put right afterwards from the old values. This keeps
      // the chain through T from one entry to the next at a load, a multiply and a store
      // (the stop decision inside it would be the blend's critical path).
      for (int y = rc.y0; y <= rc.y1; ++y) {
        const int base = y * kTile;
        const V al = vload<V>(buf + base);
        const V Tc = vload<V>(T + base);
        const V w = al * Tc;
        const V Tn = Tc * (1.f - al);
        const V cr0 = vload<V>(Cr + base), cg0 = vload<V>(Cg + base);
        const V cb0 = vload<V>(Cb + base), cd0 = vload<V>(Cd + base);
        vstore(T + base, Tn);
        vstore(Cr + base, vfma(w, splat<V>(cr), cr0));
        vstore(Cg + base, vfma(w, splat<V>(cg), cg0));
        vstore(Cb + base, vfma(w, splat<V>(cbl), cb0));
        vstore(Cd + base, vfma(w, splat<V>(z), cd0));
        if constexpr (decltype(keep_w)::value) vstore(wl + base, w);
        const typename K::M on = K::gt(w, 0.f);
        const typename K::M stop = K::and_lt(on, Tn, tmin);
        vcnt = K::inc(on, vcnt);
        vvis = K::inc(K::and_gt(on, Tc, 0.5f), vvis);
        if (__builtin_expect(K::any(stop), 0)) {
          vstore(T + base, K::pick(stop, splat<V>(0.f), Tn));
          vstore(Cr + base, K::pick(stop, cr0, vload<V>(Cr + base)));
          vstore(Cg + base, K::pick(stop, cg0, vload<V>(Cg + base)));
          vstore(Cb + base, K::pick(stop, cb0, vload<V>(Cb + base)));
          vstore(Cd + base, K::pick(stop, cd0, vload<V>(Cd + base)));
          if constexpr (decltype(keep_w)::value) vstore(wl + base, K::zero_unless(K::and_not(on, stop), w));
          vstore(Tst + base, K::pick(stop, Tc, vload<V>(Tst + base)));
          K::store_where(stop, stk + base, st.k);
          const int ns = K::count(stop);
          stops += ns;
          cnt -= ns;
          vis -= K::count(K::and_gt(stop, Tc, 0.5f));
        }
      }
      int32_t c2, v2;
      hsum2(vcnt, vvis, c2, v2);
      cnt += c2;
      vis += v2;
      lane_sum += static_cast<int64_t>(kTile) * (rc.y1 - rc.y0 + 1);
      nact -= stops;
      if (cnt > 0) kmax = st.k;
      k_count[st.k] = cnt;
      k_vis[st.k] = vis > 0 ? 1 : 0;
      return cnt;
    };
    // Features are summed per tile and written out once per tile, so the caller need not
    // zero the feature image, and a tile's image rows, W f floats apart (for 16 channels at
    // 320 pixels a multiple of 4 KB, so they share L1 sets), are not updated pair by pair.
    // Up to kDirectFeatMax channels, each entry's
    // features are blended into the tile's [16 x 16, f] sums right after its geometry
    // blend (<= 32 KB: L1). Wider features go into per-pixel lists instead: each pixel
    // gets, in tile-list order, the Gaussians blended there and their weights (slots
    // reserved by the pixel's count of candidate entries, so no sorting), and after the
    // tile's last entry every pixel sums its list in registers, up to 128 channels at a
    // time (the direct blend's sums in its order, fused: see list_sums), since a direct
    // blend of 128 channels would update a 128 KB tile of sums in L2 for every pair.
    const bool lists = f > kDirectFeatMax;
    float* const ftile = direct_feat ? feat_scratch.data() + static_cast<size_t>(thread_index()) * kTile * kTile * f : nullptr;
    if (ftile) std::fill(ftile, ftile + static_cast<size_t>(kTile) * kTile * f, 0.f);
    FeatLists* const fl = lists ? &feat_lists[thread_index()] : nullptr;
    alignas(64) int32_t lstart[kTile * kTile + 1];
    alignas(64) int32_t lcur[kTile * kTile];
    if (lists) {
      // Candidate entries per pixel (every rectangle covering it), as the slots' bound.
      alignas(64) int32_t cnt[kTile * kTile];
      for (int i = 0; i < kTile * kTile; i += kTile) vstorei(cnt + i, splati<vi16>(0));
      const vi16 lane = lane_index<vi16>();
      for (int32_t k = s; k < e_end; ++k) {
        const Rect rc = rect_in(bbox.data() + 4 * tile_g[k], tl);
        const vi16 m = (lane >= rc.x0) & (lane <= rc.x1);  // -1 inside the columns
        for (int y = rc.y0; y <= rc.y1; ++y) vstorei(cnt + y * kTile, vloadi<vi16>(cnt + y * kTile) - m);
      }
      lstart[0] = 0;
      for (int i = 0; i < kTile * kTile; ++i) lstart[i + 1] = lstart[i] + cnt[i];
      std::memcpy(lcur, lstart, sizeof(lcur));
      if (fl->g.size() < static_cast<size_t>(lstart[kTile * kTile])) {
        fl->g.resize(lstart[kTile * kTile]);
        fl->w.resize(lstart[kTile * kTile]);
      }
    }
    auto feature_blend = [&](const Staged& st) {
      // Locals, not the member f and the captured buffer pointer: those would be reloaded
      // (through `this`) for every pixel, after every store that might alias them.
      const int64_t nf = f;
      float* const ft = ftile;
      const Rect rc = st.rc;
      const float* fg = features + static_cast<size_t>(st.g) * nf;
      float* const wdst = saved_w ? wbuf.data() + e_woff[st.k] : nullptr;
      const int rw = rc.x1 - rc.x0 + 1;
      // No skip at w == 0 (a mispredicted branch on ~1 pixel in 5; adding 0 * f leaves the
      // pixel as it is).
      for (int y = rc.y0; y <= rc.y1; ++y) {
        // The row's weights were stored by the blend as one vector a few instructions
        // before: read back as that vector and taken apart in registers, since single-lane
        // loads from a 64-byte store still in the store buffer wait for it to commit.
#if defined(__AVX512F__)
        const __m512 wrow = _mm512_load_ps(wl + y * kTile);
        auto wx = [&](int x) __attribute__((always_inline)) {
          return (vf16)_mm512_permutexvar_ps(_mm512_set1_epi32(x), wrow);
        };
        if (wdst)
          _mm512_mask_storeu_ps(wdst + (y - rc.y0) * rw - rc.x0,
                                static_cast<__mmask16>(((2u << rc.x1) - 1u) & ~((1u << rc.x0) - 1u)), wrow);
#else
        auto wx = [&](int x) __attribute__((always_inline)) { return splat<vf16>(wl[y * kTile + x]); };
        if (wdst)
          for (int x = rc.x0; x <= rc.x1; ++x) wdst[(y - rc.y0) * rw + (x - rc.x0)] = wl[y * kTile + x];
#endif
        if (lists) {
          int32_t* const lg = fl->g.data();
          float* const lw = fl->w.data();
          for (int x = rc.x0; x <= rc.x1; ++x) {
            const int32_t slot = lcur[y * kTile + x]++;
            lg[slot] = st.g;
            lw[slot] = wx(x)[0];
          }
        } else if (nf == kTile) {  // 16 channels as one vector
          const vf16 g16 = vload<vf16>(fg);
          for (int x = rc.x0; x <= rc.x1; ++x) {
            float* out = ft + (y * kTile + x) * kTile;
            vstore(out, vload<vf16>(out) + wx(x) * g16);
          }
        } else {
          for (int x = rc.x0; x <= rc.x1; ++x) {
            const float w = wx(x)[0];
            float* out = ft + static_cast<size_t>(y * kTile + x) * nf;
#pragma omp simd
            for (int64_t c = 0; c < nf; ++c) out[c] += w * fg[c];
          }
        }
      }
    };
    auto entries = [&](auto keep_w) __attribute__((always_inline)) {
      if (s == e_end) return;
      Staged cur = stage_alpha(s, alb[0]);
      int32_t k = s;
      for (; k < e_end && nact > 0; ++k) {
        Staged next = cur;
        if (k + 1 < e_end) next = stage_alpha(k + 1, alb[(k + 1 - s) & 1]);
        const int cnt = stage_blend(cur, alb[(k - s) & 1], keep_w);
        if constexpr (decltype(keep_w)::value)
          if (cnt > 0) feature_blend(cur);
        cur = next;
      }
      for (; k < e_end; ++k) {  // after every pixel stopped: blended nowhere
        k_count[k] = 0;
        k_vis[k] = 0;
      }
    };
    if (f > 0) entries(std::true_type{});
    else entries(std::false_type{});
    for (int y = 0; ftile && y < tl.h; ++y)
      std::memcpy(feat + (static_cast<size_t>(tl.y0 + y) * W + tl.x0) * f,
                  ftile + static_cast<size_t>(y) * kTile * f, sizeof(float) * tl.w * f);
    if (lists) list_sums(tl, lstart, lcur, *fl, features, f, W, feat);
    for (int y = 0; y < tl.h; ++y) {
      const int j = y * kTile;
      const size_t o = static_cast<size_t>(tl.y0 + y) * W + tl.x0;
      const vi16 sk = vloadi<vi16>(stk + j);
      const vf16 Tj = sel<vf16>(sk < std::numeric_limits<int32_t>::max(), vload<vf16>(Tst + j), vload<vf16>(T + j));
      const vf16 r = vload<vf16>(Cr + j) + Tj * bg0, g = vload<vf16>(Cg + j) + Tj * bg1;
      const vf16 b = vload<vf16>(Cb + j) + Tj * bg2, a = 1.f - Tj;
      if (tl.w == kTile) {
        store_rgb16(rgb + 3 * o, r, g, b);
        vstore(depth + o, vload<vf16>(Cd + j));
        vstore(alpha + o, a);
        vstore(t_final.data() + o, Tj);
        vstorei(stop_at.data() + o, sk);
      } else {
        for (int x = 0; x < tl.w; ++x) {
          rgb[3 * (o + x)] = r[x];
          rgb[3 * (o + x) + 1] = g[x];
          rgb[3 * (o + x) + 2] = b[x];
          depth[o + x] = Cd[j + x];
          alpha[o + x] = a[x];
          t_final[o + x] = Tj[x];
          stop_at[o + x] = stk[j + x];
        }
      }
    }
    tile_kmax[t] = kmax;
  }
  lanes = lane_sum;
  // Per-Gaussian counts from the per-entry ones (no atomics in the tile loop).
#pragma omp parallel for schedule(static) num_threads(nth_short) if (n >= kParallelMinProject && nth_short > 1)
  for (int64_t i = 0; i < n; ++i) {
    int32_t c = 0;
    uint8_t vis = 0;
    for (int32_t e = g_eoff[i]; e < g_eoff[i + 1]; ++e) {
      c += k_count[e_pos[e]];
      vis |= k_vis[e_pos[e]];
    }
    touched[i] = c;
    visible[i] = vis;
  }
  ms_composite = now_ms() - t2;
}

void Raster::backward_geometry(const float* means, const float* log_scales,
                               const float* g_rgb, const float* g_depth, const float* g_alpha,
                               float* g_means, float* g_log_scales, float* g_opacity_logits,
                               float* g_colors, float* g_w2c0, float* g_pose_delta) {
  const float* w2c = w_eff;
  double t0 = now_ms();
  const int W = p.width, H = p.height;
  const int ntiles = ntx * nty;
  const int nth = std::max(1, p.threads);
  const int64_t E = g_eoff.empty() ? 0 : g_eoff[n];
  // Not zero filled: the tile loop writes the slots of every entry blended somewhere
  // (k_count > 0) and the reduction reads only those.
  eg.resize(static_cast<size_t>(E) * kEntryGrad);
  const float s2cut = p.sigma * p.sigma;
  const float mcap = std::min(s2cut, 174.f);
  const float amin = p.alpha_min, amax = p.alpha_max;
  const float bg0 = p.bg[0], bg1 = p.bg[1], bg2 = p.bg[2];

  const int nth_short = short_loop_threads(nth);  // also for the projection backward
#pragma omp parallel for schedule(dynamic, 1) num_threads(nth_short)
  for (int t = 0; t < ntiles; ++t) {
    const int32_t s = tile_off[t], e_end = tile_off[t + 1];
    if (e_end == s) continue;
    const Tile tl = tile_of(t, ntx, W, H);
    constexpr int NP = kTile * kTile;
    // AG: the colour and depth composited behind the current Gaussian (normalised by the
    // transmittance in front of it), dotted with the pixel's upstream gradient. It is all
    // the backward needs of that accumulated colour, since the update A' = al c + (1 - al) A
    // is linear: AG' = AG + al (c.G - AG).
    alignas(64) float T[NP], AG[NP];
    alignas(64) float Gr[NP], Gg[NP], Gb[NP], Gd[NP], TG[NP];
    alignas(64) int32_t lst[NP];
    const int32_t kmax = tile_kmax[t];
    for (int j = 0; j < NP; ++j) {
      const int x = j % kTile, y = j / kTile;
      const bool inside = x < tl.w && y < tl.h;
      const size_t o = static_cast<size_t>(tl.y0 + y) * W + tl.x0 + x;
      T[j] = inside ? t_final[o] : 1.f;
      lst[j] = inside ? stop_at[o] : s;  // entries k < lst[j] were blended if they passed
      AG[j] = 0.f;
      Gr[j] = inside && g_rgb ? g_rgb[3 * o] : 0.f;
      Gg[j] = inside && g_rgb ? g_rgb[3 * o + 1] : 0.f;
      Gb[j] = inside && g_rgb ? g_rgb[3 * o + 2] : 0.f;
      Gd[j] = inside && g_depth ? g_depth[o] : 0.f;
      // dL/dT_final: rgb = C + T bg and alpha = 1 - T.
      const float GT = Gr[j] * bg0 + Gg[j] * bg1 + Gb[j] * bg2 - (inside && g_alpha ? g_alpha[o] : 0.f);
      // The T_final term of dL/dalpha_i is -T_final GT / (1 - alpha_i).
      TG[j] = T[j] * GT;
    }
    for (int32_t k = kmax; k >= s; --k) {
      if (k - kPrefetch >= s) {
        const int32_t gp = tile_g[k - kPrefetch];
        __builtin_prefetch(proj.data() + static_cast<size_t>(gp) * kProj);
        __builtin_prefetch(bbox.data() + 4 * static_cast<size_t>(gp));
      }
      if (k_count[k] == 0) continue;  // blended nowhere in this tile: zero gradient
      const int32_t g = tile_g[k];
      const float* P = proj.data() + static_cast<size_t>(g) * kProj;
      const float v = P[1], ca = P[2], cb = P[3], cc = P[4];
      const float z = P[5], cr = P[7], cg = P[8], cbl = P[9];
      const Rect rc = rect_in(bbox.data() + 4 * g, tl);
      const GaussLanes gl = gauss_lanes(P, s2cut, mcap, amin, amax);
      float* dst = eg.data() + static_cast<size_t>(tile_e[k]) * kEntryGrad;
      // All rows of the entry with lane groups of one width (the forward's choice).
      auto rows = [&](const auto& c, int xb) __attribute__((always_inline)) {
        typedef std::decay_t<decltype(c.dx)> V;
        typedef VI<V> I;
        const V zero = splat<V>(0.f);
        V sr = zero, sg = zero, sb = zero, sz = zero, so = zero, s_dx = zero, s_dy = zero,
          s_dx2 = zero, s_dxdy = zero, s_dy2 = zero;
        const I kv = splati<I>(k);
        // Two passes, as in the forward: G and the alpha tests of every row first (the same
        // eval_t, so the same decisions; G is stored as 0 where a test fails, and G > 0
        // elsewhere), then the gradient pass; raw and al are recomputed from G by
        // alpha_from_G, as in eval_t.
        alignas(64) float Gb_[kTile * kTile];
        eval_rows(gl, c, rc, tl.y0, v, [&](int y, const LaneEval<V>& e) __attribute__((always_inline)) {
          vstore(Gb_ + y * kTile, Masks<V>::zero_unless(e.ok, e.G));
        });
        typedef Masks<V> K;
        V dy = splat<V>(static_cast<float>(tl.y0 + rc.y0) + 0.5f - v);  // eval_rows' sequence
        for (int y = rc.y0; y <= rc.y1; ++y, dy += 1.f) {
          const int base = y * kTile + xb;
          LaneEval<V> e;
          e.G = vload<V>(Gb_ + y * kTile);
          alpha_from_G(gl, e);
          const typename K::M ok = K::and_lt_i(K::gt(e.G, 0.f), kv, vloadi<I>(lst + base));
          const V om = 1.f - e.al;
          const V inv_om = 1.f / om;
          const V Tl = vload<V>(T + base);
          const V Tb = Tl * inv_om;
          const V w = e.al * Tb;
          const V gr = vload<V>(Gr + base), gg = vload<V>(Gg + base), gbv = vload<V>(Gb + base);
          const V gd = vload<V>(Gd + base);
          const V ag = vload<V>(AG + base);
          const V cgd = vfma(splat<V>(cr), gr, vfma(splat<V>(cg), gg, vfma(splat<V>(cbl), gbv, z * gd)));
          const V dot = cgd - ag;
          const V dal = (Tl * dot - vload<V>(TG + base)) * inv_om;
          const V dl = K::zero_unless(K::and_le(ok, e.raw, amax), dal);
          const V dm = dl * (-0.5f * e.raw);
          const V wo = K::zero_unless(ok, w);
          sr = vfma(wo, gr, sr);
          sg = vfma(wo, gg, sg);
          sb = vfma(wo, gbv, sb);
          sz = vfma(wo, gd, sz);
          so = vfma(dl, e.G, so);
          // Conic and centre terms: m = a dx^2 + 2 b dx dy + c dy^2, dy constant along a row;
          // the row scalars are applied to lane sums once per entry (see below).
          const V dmy = dm * dy;
          s_dx = vfma(dm, c.dx, s_dx);
          s_dy += dmy;
          s_dx2 = vfma(dm, c.dx2, s_dx2);
          s_dxdy = vfma(dmy, c.dx, s_dxdy);
          s_dy2 = vfma(dmy, dy, s_dy2);
          vstore(AG + base, K::pick(ok, vfma(e.al, dot, ag), ag));
          vstore(T + base, K::pick(ok, Tb, Tl));
        }
        // Lane sums, 8 of the 10 in one reduction tree (ten separate per-entry reductions
        // would be a large share of the backward compositing).
        const vf acc[8] = {fold8(sr), fold8(sg), fold8(sb), fold8(sz), fold8(so), fold8(s_dx), fold8(s_dy), fold8(s_dx2)};
        alignas(32) float t[8];
        hsumf8(acc, t);
        dst[0] = t[0];
        dst[1] = t[1];
        dst[2] = t[2];
        dst[3] = t[3];
        dst[4] = t[4];
        // dm/du = -2 (a dx + b dy), dm/dv = -2 (b dx + c dy), dm/da = dx^2, dm/db = 2 dx dy
        // (b enters m twice), dm/dc = dy^2.
        const float t_dx = t[5], t_dy = t[6];
        dst[5] = -2.f * (ca * t_dx + cb * t_dy);
        dst[6] = -2.f * (cb * t_dx + cc * t_dy);
        dst[7] = t[7];
        dst[8] = 2.f * hsumf(s_dxdy);
        dst[9] = hsumf(s_dy2);
      };
      const int h0 = rc.x0 / kLanes, h1 = rc.x1 / kLanes;
      if (h0 == h1) rows(col_lanes<vf>(gl, tl.x0, h0 * kLanes, rc.x0, rc.x1), h0 * kLanes);
      else rows(col_lanes<vf16>(gl, tl.x0, 0, rc.x0, rc.x1), 0);
    }
  }

  // ---- per-Gaussian reduction and projection backward ----------------------------------
  double t1 = now_ms();
  ms_back_composite = t1 - t0;
  // The pose gradient is summed in double per fixed block of Gaussians and the blocks in
  // order, so the result does not depend on the thread count.
  constexpr int64_t kBlock = 2048;
  const int64_t nblk = (n + kBlock - 1) / kBlock;
  std::vector<double> gw_part(static_cast<size_t>(nblk) * 12, 0.0);
#pragma omp parallel for schedule(static) num_threads(nth_short) if (n >= kParallelMinProject && nth_short > 1)
  for (int64_t blk = 0; blk < nblk; ++blk) {
    double gw[12] = {0};
    const int64_t i_end = std::min(n, (blk + 1) * kBlock);
    for (int64_t i = blk * kBlock; i < i_end; ++i) {
      float acc[kEntryGrad] = {0};
      for (int32_t e = g_eoff[i]; e < g_eoff[i + 1]; ++e)
        if (k_count[e_pos[e]] != 0)
          for (int c = 0; c < kEntryGrad; ++c) acc[c] += eg[static_cast<size_t>(e) * kEntryGrad + c];
      float* gm = g_means + 3 * i;
      gm[0] = gm[1] = gm[2] = 0.f;
      g_log_scales[i] = 0.f;
      g_colors[3 * i] = acc[0];
      g_colors[3 * i + 1] = acc[1];
      g_colors[3 * i + 2] = acc[2];
      if (g_eoff[i + 1] == g_eoff[i]) {
        g_opacity_logits[i] = 0.f;
        continue;
      }
      const float* P = proj.data() + i * kProj;
      const float op = P[6];
      g_opacity_logits[i] = acc[4] * op * (1.f - op);
      const float gu = acc[5], gv = acc[6];
      const float ga = acc[7], gb = acc[8], gc = acc[9];
      ProjScalars q = project_one(p, w2c, means + 3 * i, log_scales[i]);
      // conic Q = inv(S); dL/dS = -Q Gq Q with Gq = [[ga, gb/2], [gb/2, gc]].
      const float qa = P[2], qb = P[3], qc = P[4];
      const float h = 0.5f * gb;
      // M = Gq Q
      const float m00 = ga * qa + h * qb, m01 = ga * qb + h * qc;
      const float m10 = h * qa + gc * qb, m11 = h * qb + gc * qc;
      const float s00 = -(qa * m00 + qb * m10);
      const float s01 = -(qa * m01 + qb * m11);
      const float s11 = -(qb * m01 + qc * m11);
      const float gcxx = s00, gcyy = s11, gcxy = 2.f * s01;
      const float x = q.x, y = q.y, z = q.z;
      const float iz = 1.f / z, iz2 = iz * iz;
      const float fx = p.fx, fy = p.fy;
      const float k = q.s2 * iz2;
      const float gs2 = gcxx * (fx * fx) * (1.f + q.tx * q.tx) * iz2 +
                        gcxy * (fx * fy) * (q.tx * q.ty) * iz2 +
                        gcyy * (fy * fy) * (1.f + q.ty * q.ty) * iz2;
      g_log_scales[i] = gs2 * 2.f * q.s2;
      const float gtx = gcxx * k * (fx * fx) * 2.f * q.tx + gcxy * k * (fx * fy) * q.ty;
      const float gty = gcyy * k * (fy * fy) * 2.f * q.ty + gcxy * k * (fx * fy) * q.tx;
      const float gtx_c = gtx * q.clamp_x, gty_c = gty * q.clamp_y;
      const float gx = gu * fx * iz + gtx_c * iz;
      const float gy = gv * fy * iz + gty_c * iz;
      const float gz = acc[3] - gu * fx * x * iz2 - gv * fy * y * iz2 - gtx_c * x * iz2 -
                       gty_c * y * iz2 - 2.f * iz * (gcxx * (q.cxx - p.eps2d) + gcxy * q.cxy +
                                                     gcyy * (q.cyy - p.eps2d));
      const float* m = means + 3 * i;
      gm[0] = w2c[0] * gx + w2c[4] * gy + w2c[8] * gz;
      gm[1] = w2c[1] * gx + w2c[5] * gy + w2c[9] * gz;
      gm[2] = w2c[2] * gx + w2c[6] * gy + w2c[10] * gz;
      const float gp[3] = {gx, gy, gz};
      for (int r = 0; r < 3; ++r) {
        gw[4 * r + 0] += static_cast<double>(gp[r]) * m[0];
        gw[4 * r + 1] += static_cast<double>(gp[r]) * m[1];
        gw[4 * r + 2] += static_cast<double>(gp[r]) * m[2];
        gw[4 * r + 3] += gp[r];
      }
    }
    std::memcpy(gw_part.data() + 12 * blk, gw, sizeof(gw));
  }
  double gw_total[12] = {0};
  for (int64_t blk = 0; blk < nblk; ++blk)
    for (int c = 0; c < 12; ++c) gw_total[c] += gw_part[12 * blk + c];
  // dL/dW (bottom row zero) -> dL/dW0 = E^T dL/dW and dL/dxi = <dL/dW W0^T, dE/dxi>.
  double gW[16] = {0};
  for (int c = 0; c < 12; ++c) gW[c] = gw_total[c];
  if (!has_pose) {
    for (int c = 0; c < 16; ++c) g_w2c0[c] = static_cast<float>(gW[c]);
  } else {
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) {
        double acc = 0;
        for (int k = 0; k < 4; ++k) acc += pose_E[4 * k + i] * gW[4 * k + j];
        g_w2c0[4 * i + j] = static_cast<float>(acc);
      }
    double gE[16];
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) {
        double acc = 0;
        for (int k = 0; k < 4; ++k) acc += gW[4 * i + k] * static_cast<double>(w0[4 * j + k]);
        gE[4 * i + j] = acc;
      }
    if (g_pose_delta)
      for (int k = 0; k < 6; ++k) {
        double acc = 0;
        for (int e = 0; e < 16; ++e) acc += gE[e] * pose_J[k][e];
        g_pose_delta[k] = static_cast<float>(acc);
      }
  }
  ms_back_project = now_ms() - t1;
}

void Raster::backward_features(const float* g_feat, float* g_features) {
  double t0 = now_ms();
  const int W = p.width, H = p.height;
  const int ntiles = ntx * nty;
  const int nth = std::max(1, p.threads);
  const int64_t E = g_eoff.empty() ? 0 : g_eoff[n];
  if (!saved_w) {
    std::fill(g_features, g_features + static_cast<size_t>(n) * f, 0.f);
    ms_back_features = now_ms() - t0;
    return;
  }
  // Tile by tile, each entry's sum of w g over its rectangle goes to a per-entry slot; then
  // each Gaussian adds its entries' slots in entry order. Channels in passes of up to 128
  // (8 vectors of 16, summed in registers), g_feat read where it lies: for 128 channels one
  // pass reads the g_feat image once, where 16-channel slices would read it eight times in
  // 64-byte pieces 512 bytes apart, and the row loops' mispredicted exits are paid
  // once per pass instead of once per slice. The slots take E x min(f, 128) floats (26 MB
  // at 30k Gaussians and 128 channels). Slots are written for entries blended somewhere
  // (k_count > 0) and only those are read.
  const int64_t fb = std::min<int64_t>(f, 8 * kTile);  // channels per pass
  const int64_t fbp = (fb + kTile - 1) / kTile * kTile;
  eg_feat.resize(static_cast<size_t>(E) * fbp);
  const int nth_short = short_loop_threads(nth);
  // The one-vector passes' tile copy (f <= 16, or the last 1-16 channels of a wider f).
  feat_scratch.resize(std::max(feat_scratch.size(), static_cast<size_t>(nth_short) * kTile * kTile * kTile));
  for (int64_t c0 = 0; c0 < f; c0 += fb) {
    const int64_t fc = std::min(fb, f - c0);  // channels c0 .. c0 + fc - 1
    const int nsl = static_cast<int>((fc + kTile - 1) / kTile);
    const int last = static_cast<int>(fc - kTile * (nsl - 1));  // channels in the last vector
    auto pass = [&](auto nsl_c) {
      constexpr int ns = decltype(nsl_c)::value;
      // Independent FMA chains: with fewer than four vectors per pixel, even and odd rows
      // go to two sets of partial sums (round robin within a row would need a second,
      // mispredicted loop for the remainder of every row).
      constexpr int nc = ns >= 4 ? 1 : 2;
#pragma omp parallel for schedule(dynamic, 1) num_threads(nth_short)
      for (int t = 0; t < ntiles; ++t) {
        const int32_t s = tile_off[t], e_end = tile_off[t + 1];
        if (e_end == s) continue;
        const Tile tl = tile_of(t, ntx, W, H);
        // One vector per pixel: the tile's block is copied into a contiguous [16 x 16, 16]
        // buffer first (in the image, its rows are W f floats apart, a multiple of 4 KB at
        // 320 pixels and 16 channels: all sixteen shared L1 sets). Wider passes read g_feat
        // in place (their block is 8 times larger than L1 anyway).
        const float* gbase;
        int64_t ps, rs;  // pixel and row strides of the block, in floats
        if constexpr (ns == 1) {
          float* const gt = feat_scratch.data() + static_cast<size_t>(thread_index()) * kTile * kTile * kTile;
          for (int y = 0; y < tl.h; ++y) {
            const float* src = g_feat + (static_cast<size_t>(tl.y0 + y) * W + tl.x0) * f + c0;
            float* dst = gt + static_cast<size_t>(y) * kTile * kTile;
            if (f == kTile) std::memcpy(dst, src, sizeof(float) * tl.w * kTile);  // whole rows
            else
              for (int x = 0; x < tl.w; ++x) std::memcpy(dst + x * kTile, src + x * f, sizeof(float) * fc);
          }
          gbase = gt;
          ps = kTile;
          rs = kTile * kTile;
        } else {
          gbase = g_feat + (static_cast<size_t>(tl.y0) * W + tl.x0) * f + c0;
          ps = f;
          rs = static_cast<int64_t>(W) * f;
        }
        for (int32_t k = s; k < e_end; ++k) {
          if (k_count[k] == 0) continue;
          const int32_t e = tile_e[k];
          const Rect rc = rect_in(bbox.data() + 4 * tile_g[k], tl);
          const float* wsrc = wbuf.data() + e_woff[k];
          vf16 acc[nc][ns];
          for (int c = 0; c < nc; ++c)
            for (int j = 0; j < ns; ++j) acc[c][j] = splat<vf16>(0.f);
          // Not skipped when w == 0 (the branch mispredicted on ~1 pixel in 5): adding
          // 0 * g leaves the sum as it is.
          auto add = [&](int c, const float* g) __attribute__((always_inline)) {
            const vf16 w = splat<vf16>(*wsrc++);
            for (int j = 0; j + 1 < ns; ++j) acc[c][j] = vfma(w, vload<vf16>(g + kTile * j), acc[c][j]);
            // The last vector: never read past channel f (the image's last pixel).
            acc[c][ns - 1] = vfma(w, load_first(g + kTile * (ns - 1), last), acc[c][ns - 1]);
          };
          const int rw = rc.x1 - rc.x0 + 1;
          auto row = [&](int y, auto c_c) __attribute__((always_inline)) {
            const float* g = gbase + y * rs + rc.x0 * ps;
            for (int x = 0; x < rw; ++x) add(decltype(c_c)::value, g + x * ps);
          };
          int y = rc.y0;
          if constexpr (nc == 2)
            for (; y + 1 <= rc.y1; y += 2) {
              row(y, std::integral_constant<int, 0>{});
              row(y + 1, std::integral_constant<int, 1>{});
            }
          for (; y <= rc.y1; ++y) row(y, std::integral_constant<int, 0>{});
          float* dst = eg_feat.data() + static_cast<size_t>(e) * fbp;
          for (int j = 0; j < ns; ++j) {
            vf16 sum = acc[0][j];
            for (int c = 1; c < nc; ++c) sum += acc[c][j];
            vstore(dst + kTile * j, sum);
          }
        }
      }
    };
    with_vectors(nsl, pass);
#pragma omp parallel for schedule(static) num_threads(nth_short) if (n >= kParallelMinProject && nth_short > 1)
    for (int64_t i = 0; i < n; ++i) {
      float* out = g_features + static_cast<size_t>(i) * f + c0;
      for (int64_t c = 0; c < fc; ++c) out[c] = 0.f;
      for (int32_t e = g_eoff[i]; e < g_eoff[i + 1]; ++e) {
        if (k_count[e_pos[e]] == 0) continue;
        const float* src = eg_feat.data() + static_cast<size_t>(e) * fbp;
#pragma omp simd
        for (int64_t c = 0; c < fc; ++c) out[c] += src[c];
      }
    }
  }
  ms_back_features = now_ms() - t0;
}

}  // namespace gsffcpu
