// Kernels of the compiled CPU rasterizer (see render_cpu.h and gsffkit/engine/render/api.py).
//
// Layout: each 16x16 tile is composited Gaussian-major: for every Gaussian of the tile's
// depth-sorted list, the rows of its pixel rectangle are processed in 8-lane halves whose
// per-pixel state (T, colour, depth, last index) lives in tile-local arrays, so the lane loop
// is branch-free and vectorises. Whether a rectangle needs one or both halves of a row is
// decided once per (Gaussian, tile) entry, and the row-independent column terms (dx, a dx^2,
// the column mask) are computed once per entry too. Lane selects are bit operations (sel()),
// not vector ternaries, which GCC lowers through scalar mask code when AVX-512 is enabled.
//
// The file must be compiled with -ffp-contract=off: the forward, the feature pass and the
// backward recompute alpha with the same inline function and their skip decisions must agree
// bit for bit. Fused multiply-adds appear only where written out (vfma(): the exp polynomial,
// which is the same inline code in every pass, and the backward's accumulations, which no
// skip decision reads).
#include "render_cpu.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <limits>

#if defined(__AVX__)
#include <immintrin.h>
#endif

#ifdef _OPENMP
#include <omp.h>
#endif

namespace gsffcpu {
namespace {

// 8 lanes: one AVX2 register (two SSE registers on CPUs without AVX2; GCC/Clang vector
// extensions lower them to whatever the target has). With AVX-512 the build gets 32 vector
// registers (fewer spills) but keeps 8 lanes: 16-lane rows measured slower here (more
// lanes per candidate pair for the small rectangles of SLAM maps, and masked selects).
constexpr int kLanes = 8;
static_assert(kTile % kLanes == 0 && kTile / kLanes <= 2, "a tile row is one or two groups");
// Per-Gaussian loops shorter than this run on the calling thread: they take well under a
// millisecond, and on a busy machine an OpenMP barrier can cost more than that.
constexpr int64_t kParallelMin = 1 << 17;
constexpr float kRadiusCap = 16777216.f;  // 1 << 24, as projection.RADIUS_CAP

// Forward, feature pass and backward evaluate alpha with eval_lanes(), so their skip
// decisions agree bit for bit.
typedef float vf __attribute__((vector_size(4 * kLanes)));
typedef int32_t vi __attribute__((vector_size(4 * kLanes)));

inline vf splat(float a) { return vf{a, a, a, a, a, a, a, a}; }
inline vi splati(int32_t a) { return vi{a, a, a, a, a, a, a, a}; }
// Lane selects as bit operations (m lanes are all ones or all zeros). The vector ternary
// `m ? a : b` means the same, but GCC lowers it through scalar mask code when AVX-512 is on.
inline vf sel(vi m, vf a, vf b) { return (vf)(((vi)a & m) | ((vi)b & ~m)); }
inline vi seli(vi m, vi a, vi b) { return (a & m) | (b & ~m); }
template <typename V>
V lane_index() {
  V r;
  for (int i = 0; i < kLanes; ++i) r[i] = i;
  return r;
}
// a < b ? a : b lane-wise (exactly what minps computes).
inline vf vmin(vf a, vf b) {
#if defined(__AVX__)
  return _mm256_min_ps(a, b);
#else
  return sel(a < b, a, b);
#endif
}
inline vf vload(const float* p) { vf r; std::memcpy(&r, p, sizeof(r)); return r; }
inline vi vloadi(const int32_t* p) { vi r; std::memcpy(&r, p, sizeof(r)); return r; }
inline void vstore(float* p, vf a) { std::memcpy(p, &a, sizeof(a)); }
inline void vstorei(int32_t* p, vi a) { std::memcpy(p, &a, sizeof(a)); }
inline int32_t hsum(vi a) { return a[0] + a[1] + a[2] + a[3] + a[4] + a[5] + a[6] + a[7]; }
inline float hsumf(vf a) {
  return ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
}

// a * b + c: one fused multiply-add where the target has FMA (the exp polynomial only; it is
// the same inline code in forward and backward, so their results still agree bit for bit).
inline vf vfma(vf a, vf b, vf c) {
#if defined(__FMA__) && defined(__AVX__)
  return _mm256_fmadd_ps(a, b, c);
#else
  return a * b + c;
#endif
}

// exp(x) for -87 <= x <= 0 (Cephes expf polynomial, ~1 ulp); callers clamp the argument.
inline vf vexp_neg(vf x) {
  const vf magic = splat(12582912.f);  // 1.5 * 2^23: round to nearest integer
  const vf n = vfma(x, splat(1.44269504088896341f), magic) - magic;
  vf r = vfma(n, splat(-0.693359375f), x);
  r = vfma(n, splat(2.12194440e-4f), r);
  vf p = splat(1.9875691500E-4f);
  p = vfma(p, r, splat(1.3981999507E-3f));
  p = vfma(p, r, splat(8.3334519073E-3f));
  p = vfma(p, r, splat(4.1665795894E-2f));
  p = vfma(p, r, splat(1.6666665459E-1f));
  p = vfma(p, r, splat(5.0000001201E-1f));
  p = vfma(p, r * r, r) + 1.f;
  const vi bits = (__builtin_convertvector(n, vi) + 127) << 23;
  return p * (vf)bits;  // same-size vector cast: a bit cast
}

const vf kLaneF = lane_index<vf>();
const vi kLaneI = lane_index<vi>();

// Per-Gaussian constants of the lane loop.
struct GaussLanes {
  float u, ca, cb2, amin, amax, s2cut, op;
};

struct LaneEval {
  vf dx, G, raw, al;
  vi ok;  // inside the rectangle, within sigma_extent, alpha >= alpha_min
};

// Column terms of pixels xb..xb+kLanes-1 (tile-local) of any row: dx and "inside the rectangle's
// column range". They do not depend on the row, so each entry computes them once per half.
struct ColLanes {
  vf dx, adx2, dx2;  // dx, a dx^2 (the first term of m) and dx^2
  vi in;
};

inline ColLanes col_lanes(const GaussLanes& gl, int x0, int xb, int rx0, int rx1) {
  ColLanes c;
  const vi xi = splati(xb) + kLaneI;
  c.dx = (splat(static_cast<float>(x0 + xb)) + kLaneF) + 0.5f - gl.u;
  c.adx2 = gl.ca * c.dx * c.dx;
  c.dx2 = c.dx * c.dx;
  c.in = (xi >= rx0) & (xi <= rx1);
  return c;
}

// One row of lanes given its column terms and the row terms bdy = 2 b dy, cdy = c dy^2.
inline LaneEval eval_lanes(const GaussLanes& gl, const ColLanes& c, float bdy, float cdy) {
  LaneEval e;
  e.dx = c.dx;
  const vf m = c.adx2 + bdy * e.dx + cdy;
  // m <= sigma^2 is all that is used; capping m at 174 keeps exp's argument >= -87.
  e.G = vexp_neg(-0.5f * vmin(m, splat(174.f)));
  e.raw = gl.op * e.G;
  e.al = vmin(splat(gl.amax), e.raw);
  e.ok = c.in & (m <= gl.s2cut) & (e.al >= gl.amin);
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

// Rectangle of Gaussian g inside tile tl, in tile-local inclusive coordinates.
struct Rect {
  int x0, y0, x1, y1;
};

inline Rect rect_in(const int32_t* bb, const Tile& tl) {
  Rect r;
  r.x0 = std::max(bb[0], tl.x0) - tl.x0;
  r.y0 = std::max(bb[1], tl.y0) - tl.y0;
  r.x1 = std::min(bb[2], tl.x0 + tl.w - 1) - tl.x0;
  r.y1 = std::min(bb[3], tl.y0 + tl.h - 1) - tl.y0;
  return r;
}

// Stable LSD radix sort of indices by non-negative float keys (ties keep index order).
void sort_by_depth(const std::vector<float>& key, std::vector<int32_t>& idx) {
  const size_t m = idx.size();
  std::vector<int32_t> tmp(m);
  std::vector<uint32_t> k(m), ktmp(m);
  for (size_t i = 0; i < m; ++i) std::memcpy(&k[i], &key[idx[i]], 4);
  for (int shift = 0; shift < 32; shift += 8) {
    size_t count[257] = {0};
    for (size_t i = 0; i < m; ++i) count[((k[i] >> shift) & 255u) + 1]++;
    for (int b = 0; b < 256; ++b) count[b + 1] += count[b];
    for (size_t i = 0; i < m; ++i) {
      size_t pos = count[(k[i] >> shift) & 255u]++;
      tmp[pos] = idx[i];
      ktmp[pos] = k[i];
    }
    idx.swap(tmp);
    k.swap(ktmp);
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
                     const float* features, const float* w2c, float* rgb, float* depth,
                     float* alpha, float* feat, uint8_t* visible, int32_t* touched,
                     int32_t* radii, bool save_w) {
  p = params;
  n = n_;
  f = features ? f_ : 0;
  saved_w = save_w && f > 0;
  const int W = p.width, H = p.height;
  ntx = (W + kTile - 1) / kTile;
  nty = (H + kTile - 1) / kTile;
  const int ntiles = ntx * nty;
  const int nth = std::max(1, p.threads);

  // ---- projection ----------------------------------------------------------------------
  double t0 = now_ms();
  proj.assign(static_cast<size_t>(n) * kProj, 0.f);
  bbox.assign(static_cast<size_t>(n) * 4, 0);
  std::vector<int32_t> ntiles_g(n, 0);
  std::vector<float> zkey(n, 0.f);
  const float wi = static_cast<float>(W), hi = static_cast<float>(H);
#pragma omp parallel for schedule(static) num_threads(nth) if (n >= kParallelMin)
  for (int64_t i = 0; i < n; ++i) {
    radii[i] = 0;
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
  std::vector<int32_t> order;
  order.reserve(n);
  for (int64_t i = 0; i < n; ++i)
    if (ntiles_g[i] > 0) order.push_back(static_cast<int32_t>(i));
  sort_by_depth(zkey, order);
  g_eoff.assign(n + 1, 0);
  for (int64_t i = 0; i < n; ++i) g_eoff[i + 1] = g_eoff[i] + ntiles_g[i];
  const int64_t E = g_eoff[n];
  tile_off.assign(ntiles + 1, 0);
  for (int32_t g : order) {
    const int32_t* bb = bbox.data() + 4 * g;
    for (int ty = bb[1] / kTile; ty <= bb[3] / kTile; ++ty)
      for (int tx = bb[0] / kTile; tx <= bb[2] / kTile; ++tx) tile_off[ty * ntx + tx + 1]++;
  }
  for (int t = 0; t < ntiles; ++t) tile_off[t + 1] += tile_off[t];
  tile_g.assign(E, 0);
  tile_e.assign(E, 0);
  e_tile.assign(E, 0);
  {
    std::vector<int32_t> cursor(tile_off.begin(), tile_off.end() - 1);
    for (int32_t g : order) {
      const int32_t* bb = bbox.data() + 4 * g;
      int32_t e = g_eoff[g];
      for (int ty = bb[1] / kTile; ty <= bb[3] / kTile; ++ty)
        for (int tx = bb[0] / kTile; tx <= bb[2] / kTile; ++tx, ++e) {
          const int t = ty * ntx + tx;
          const int32_t pos = cursor[t]++;
          tile_g[pos] = g;
          tile_e[pos] = e;
          e_tile[e] = t;
        }
    }
  }
  // Candidate pairs (rect areas) and, for the feature backward, per-entry weight offsets.
  e_woff.assign(saved_w ? E + 1 : 0, 0);
  int64_t area_sum = 0;
  {
    std::vector<int64_t> area(E, 0);
#pragma omp parallel for schedule(static) num_threads(nth) if (E >= kParallelMin)
    for (int64_t k = 0; k < E; ++k) {
      const int32_t g = tile_g[k];
      const Tile tl = tile_of(e_tile[tile_e[k]], ntx, W, H);
      const Rect rc = rect_in(bbox.data() + 4 * g, tl);
      area[tile_e[k]] = static_cast<int64_t>(rc.x1 - rc.x0 + 1) * (rc.y1 - rc.y0 + 1);
    }
    for (int64_t e = 0; e < E; ++e) {
      if (saved_w) e_woff[e + 1] = e_woff[e] + area[e];
      area_sum += area[e];
    }
  }
  pairs = area_sum;
  if (saved_w) wbuf.assign(static_cast<size_t>(e_woff[E]), 0.f);
  else wbuf.clear();

  // ---- compositing -----------------------------------------------------------------------
  double t2 = now_ms();
  ms_bin = t2 - t1;
  e_count.assign(E, 0);
  e_vis.assign(E, 0);
  t_final.assign(static_cast<size_t>(W) * H, 1.f);
  last.assign(static_cast<size_t>(W) * H, -1);
  const float s2cut = p.sigma * p.sigma;
  const float amin = p.alpha_min, amax = p.alpha_max, tmin = p.t_min;
  int64_t lane_sum = 0;
#pragma omp parallel for schedule(dynamic, 1) num_threads(nth) reduction(+ : lane_sum)
  for (int t = 0; t < ntiles; ++t) {
    const Tile tl = tile_of(t, ntx, W, H);
    alignas(64) float T[kTile * kTile], Cr[kTile * kTile], Cg[kTile * kTile],
        Cb[kTile * kTile], Cd[kTile * kTile], wl[kTile * kTile];
    alignas(64) int32_t lst[kTile * kTile], act[kTile * kTile];
    const int32_t s = tile_off[t], e_end = tile_off[t + 1];
    int nact = 0;
    for (int j = 0; j < kTile * kTile; ++j) {
      const bool inside = (j % kTile) < tl.w && (j / kTile) < tl.h;
      T[j] = 1.f;
      Cr[j] = Cg[j] = Cb[j] = Cd[j] = 0.f;
      act[j] = inside ? -1 : 0;
      lst[j] = s - 1;
      wl[j] = 0.f;
      nact += inside;
    }
    for (int32_t k = s; k < e_end && nact > 0; ++k) {
      const int32_t g = tile_g[k];
      const float* P = proj.data() + static_cast<size_t>(g) * kProj;
      const float u = P[0], v = P[1], ca = P[2], cb2 = 2.f * P[3], cc = P[4], z = P[5];
      const float op = P[6], cr = P[7], cg = P[8], cbl = P[9];
      const Rect rc = rect_in(bbox.data() + 4 * g, tl);
      const GaussLanes gl{u, ca, cb2, amin, amax, s2cut, op};
      vi vcnt = splati(0), vvis = splati(0), vstop = splati(0);
      const vi kv = splati(k);
      // One lane group: pixels h*kLanes.. of tile row y.
      auto group = [&](int y, int h, const ColLanes& c, float bdy, float cdy) __attribute__((always_inline)) {
        const int base = y * kTile + h * kLanes;
        const LaneEval e = eval_lanes(gl, c, bdy, cdy);
        const vf Tc = vload(T + base);
        const vi a = vloadi(act + base);
        const vi ok = e.ok & a;
        const vf Tn = Tc * (1.f - e.al);
        const vi stop = ok & (Tn < tmin);
        const vi blend = ok & ~stop;
        const vf w = sel(blend, e.al * Tc, splat(0.f));
        vstore(Cr + base, vload(Cr + base) + w * cr);
        vstore(Cg + base, vload(Cg + base) + w * cg);
        vstore(Cb + base, vload(Cb + base) + w * cbl);
        vstore(Cd + base, vload(Cd + base) + w * z);
        vstore(wl + base, w);
        vstore(T + base, sel(blend, Tn, Tc));
        vstorei(act + base, a & ~stop);
        vstorei(lst + base, seli(blend, kv, vloadi(lst + base)));
        vcnt -= blend;
        vvis -= blend & (Tc > 0.5f);
        vstop -= stop;
      };
      // With 8 lanes a rectangle covers one or both halves of the 16-pixel tile row (with 16
      // lanes always one group); the choice is made once per entry so that the row loop has no data-dependent inner branch.
      const int h0 = rc.x0 / kLanes, h1 = rc.x1 / kLanes;
      const ColLanes c0 = col_lanes(gl, tl.x0, h0 * kLanes, rc.x0, rc.x1);
      const ColLanes c1 = col_lanes(gl, tl.x0, h1 * kLanes, rc.x0, rc.x1);
      lane_sum += static_cast<int64_t>(kLanes) * (h1 - h0 + 1) * (rc.y1 - rc.y0 + 1);
      if (h0 == h1) {
        for (int y = rc.y0; y <= rc.y1; ++y) {
          const float dy = static_cast<float>(tl.y0 + y) + 0.5f - v;
          group(y, h0, c0, cb2 * dy, cc * dy * dy);
        }
      } else {
        for (int y = rc.y0; y <= rc.y1; ++y) {
          const float dy = static_cast<float>(tl.y0 + y) + 0.5f - v;
          const float cdy = cc * dy * dy;
          const float bdy = cb2 * dy;
          group(y, 0, c0, bdy, cdy);
          group(y, 1, c1, bdy, cdy);
        }
      }
      const int cnt = hsum(vcnt), vis = hsum(vvis), stops = hsum(vstop);
      nact -= stops;
      e_count[tile_e[k]] = cnt;
      e_vis[tile_e[k]] = vis > 0 ? 1 : 0;
      if (cnt > 0) {
        if (f > 0) {
          const float* fg = features + static_cast<size_t>(g) * f;
          float* wdst = saved_w ? wbuf.data() + e_woff[tile_e[k]] : nullptr;
          const int rw = rc.x1 - rc.x0 + 1;
          for (int y = rc.y0; y <= rc.y1; ++y)
            for (int x = rc.x0; x <= rc.x1; ++x) {
              const float w = wl[y * kTile + x];
              if (wdst) wdst[(y - rc.y0) * rw + (x - rc.x0)] = w;
              if (w == 0.f) continue;
              float* out = feat + (static_cast<size_t>(tl.y0 + y) * W + tl.x0 + x) * f;
#pragma omp simd
              for (int64_t c = 0; c < f; ++c) out[c] += w * fg[c];
            }
        }
      }
    }
    for (int y = 0; y < tl.h; ++y)
      for (int x = 0; x < tl.w; ++x) {
        const int j = y * kTile + x;
        const size_t o = static_cast<size_t>(tl.y0 + y) * W + tl.x0 + x;
        rgb[3 * o] = Cr[j] + T[j] * p.bg[0];
        rgb[3 * o + 1] = Cg[j] + T[j] * p.bg[1];
        rgb[3 * o + 2] = Cb[j] + T[j] * p.bg[2];
        depth[o] = Cd[j];
        alpha[o] = 1.f - T[j];
        t_final[o] = T[j];
        last[o] = lst[j];
      }
  }
  lanes = lane_sum;
  // Per-Gaussian counts from the per-entry ones (no atomics in the tile loop).
#pragma omp parallel for schedule(static) num_threads(nth) if (n >= kParallelMin)
  for (int64_t i = 0; i < n; ++i) {
    int32_t c = 0;
    uint8_t vis = 0;
    for (int32_t e = g_eoff[i]; e < g_eoff[i + 1]; ++e) {
      c += e_count[e];
      vis |= e_vis[e];
    }
    touched[i] = c;
    visible[i] = vis;
  }
  ms_composite = now_ms() - t2;
}

void Raster::backward_geometry(const float* means, const float* log_scales, const float* w2c,
                               const float* g_rgb, const float* g_depth, const float* g_alpha,
                               float* g_means, float* g_log_scales, float* g_opacity_logits,
                               float* g_colors, float* g_w2c) {
  double t0 = now_ms();
  const int W = p.width, H = p.height;
  const int ntiles = ntx * nty;
  const int nth = std::max(1, p.threads);
  const int64_t E = g_eoff.empty() ? 0 : g_eoff[n];
  std::vector<float> eg(static_cast<size_t>(E) * kEntryGrad, 0.f);
  const float s2cut = p.sigma * p.sigma;
  const float amin = p.alpha_min, amax = p.alpha_max;
  const float bg0 = p.bg[0], bg1 = p.bg[1], bg2 = p.bg[2];

#pragma omp parallel for schedule(dynamic, 1) num_threads(nth)
  for (int t = 0; t < ntiles; ++t) {
    const int32_t s = tile_off[t], e_end = tile_off[t + 1];
    if (e_end == s) continue;
    const Tile tl = tile_of(t, ntx, W, H);
    constexpr int NP = kTile * kTile;
    alignas(64) float T[NP], Ar[NP], Ag[NP], Ab[NP], Ad[NP];
    alignas(64) float Gr[NP], Gg[NP], Gb[NP], Gd[NP], TG[NP];
    alignas(64) int32_t lst[NP];
    int32_t kmax = s - 1;
    for (int j = 0; j < NP; ++j) {
      const int x = j % kTile, y = j / kTile;
      const bool inside = x < tl.w && y < tl.h;
      const size_t o = static_cast<size_t>(tl.y0 + y) * W + tl.x0 + x;
      T[j] = inside ? t_final[o] : 1.f;
      lst[j] = inside ? last[o] : s - 1;
      kmax = std::max(kmax, lst[j]);
      Ar[j] = Ag[j] = Ab[j] = Ad[j] = 0.f;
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
      if (e_count[tile_e[k]] == 0) continue;  // blended nowhere in this tile: zero gradient
      const int32_t g = tile_g[k];
      const float* P = proj.data() + static_cast<size_t>(g) * kProj;
      const float u = P[0], v = P[1], ca = P[2], cb = P[3], cb2 = 2.f * P[3], cc = P[4];
      const float z = P[5], op = P[6], cr = P[7], cg = P[8], cbl = P[9];
      const Rect rc = rect_in(bbox.data() + 4 * g, tl);
      const GaussLanes gl{u, ca, cb2, amin, amax, s2cut, op};
      const vf zero = splat(0.f);
      vf sr = zero, sg = zero, sb = zero, sz = zero, so = zero, s_dx = zero, s_dy = zero,
         s_dx2 = zero, s_dxdy = zero, s_dy2 = zero;
      const vi kv = splati(k);
      auto group = [&](int y, int h, const ColLanes& c, float dy, float bdy,
                       float cdy) __attribute__((always_inline)) {
        const int base = y * kTile + h * kLanes;
        const LaneEval e = eval_lanes(gl, c, bdy, cdy);
        const vi ok = e.ok & (kv <= vloadi(lst + base));
        const vf om = 1.f - e.al;
        const vf inv_om = 1.f / om;
        const vf Tb = vload(T + base) * inv_om;
        const vf w = e.al * Tb;
        const vf gr = vload(Gr + base), gg = vload(Gg + base), gbv = vload(Gb + base);
        const vf gd = vload(Gd + base);
        const vf ar = vload(Ar + base), ag = vload(Ag + base), ab = vload(Ab + base);
        const vf ad = vload(Ad + base);
        const vf dot = vfma(cr - ar, gr, vfma(cg - ag, gg, vfma(cbl - ab, gbv, (z - ad) * gd)));
        const vf dal = Tb * dot - vload(TG + base) * inv_om;
        const vf dl = sel(ok & (e.raw <= amax), dal, zero);
        const vf dm = dl * (-0.5f * e.raw);
        const vf wo = sel(ok, w, zero);
        sr = vfma(wo, gr, sr);
        sg = vfma(wo, gg, sg);
        sb = vfma(wo, gbv, sb);
        sz = vfma(wo, gd, sz);
        so = vfma(dl, e.G, so);
        // Conic and centre terms: m = a dx^2 + 2 b dx dy + c dy^2, dy constant along a row;
        // the row scalars are applied to lane sums once per entry (see below).
        const vf dmy = dm * dy;
        s_dx = vfma(dm, e.dx, s_dx);
        s_dy += dmy;
        s_dx2 = vfma(dm, c.dx2, s_dx2);
        s_dxdy = vfma(dmy, e.dx, s_dxdy);
        s_dy2 = vfma(dmy, splat(dy), s_dy2);
        vstore(Ar + base, sel(ok, vfma(e.al, splat(cr), om * ar), ar));
        vstore(Ag + base, sel(ok, vfma(e.al, splat(cg), om * ag), ag));
        vstore(Ab + base, sel(ok, vfma(e.al, splat(cbl), om * ab), ab));
        vstore(Ad + base, sel(ok, vfma(e.al, splat(z), om * ad), ad));
        vstore(T + base, sel(ok, Tb, vload(T + base)));
      };
      const int h0 = rc.x0 / kLanes, h1 = rc.x1 / kLanes;
      const ColLanes c0 = col_lanes(gl, tl.x0, h0 * kLanes, rc.x0, rc.x1);
      const ColLanes c1 = col_lanes(gl, tl.x0, h1 * kLanes, rc.x0, rc.x1);
      if (h0 == h1) {
        for (int y = rc.y0; y <= rc.y1; ++y) {
          const float dy = static_cast<float>(tl.y0 + y) + 0.5f - v;
          group(y, h0, c0, dy, cb2 * dy, cc * dy * dy);
        }
      } else {
        for (int y = rc.y0; y <= rc.y1; ++y) {
          const float dy = static_cast<float>(tl.y0 + y) + 0.5f - v;
          const float cdy = cc * dy * dy;
          const float bdy = cb2 * dy;
          group(y, 0, c0, dy, bdy, cdy);
          group(y, 1, c1, dy, bdy, cdy);
        }
      }
      float* dst = eg.data() + static_cast<size_t>(tile_e[k]) * kEntryGrad;
      dst[0] = hsumf(sr);
      dst[1] = hsumf(sg);
      dst[2] = hsumf(sb);
      dst[3] = hsumf(sz);
      dst[4] = hsumf(so);
      // dm/du = -2 (a dx + b dy), dm/dv = -2 (b dx + c dy), dm/da = dx^2, dm/db = 2 dx dy
      // (b enters m twice), dm/dc = dy^2.
      const float t_dx = hsumf(s_dx), t_dy = hsumf(s_dy);
      dst[5] = -2.f * (ca * t_dx + cb * t_dy);
      dst[6] = -2.f * (cb * t_dx + cc * t_dy);
      dst[7] = hsumf(s_dx2);
      dst[8] = 2.f * hsumf(s_dxdy);
      dst[9] = hsumf(s_dy2);
    }
  }

  // ---- per-Gaussian reduction and projection backward ----------------------------------
  double t1 = now_ms();
  ms_back_composite = t1 - t0;
  double gw_total[12] = {0};
#pragma omp parallel num_threads(nth) if (n >= kParallelMin)
  {
    double gw[12] = {0};
#pragma omp for schedule(static)
    for (int64_t i = 0; i < n; ++i) {
      float acc[kEntryGrad] = {0};
      for (int32_t e = g_eoff[i]; e < g_eoff[i + 1]; ++e)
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
#pragma omp critical
    for (int c = 0; c < 12; ++c) gw_total[c] += gw[c];
  }
  for (int c = 0; c < 12; ++c) g_w2c[c] = static_cast<float>(gw_total[c]);
  for (int c = 12; c < 16; ++c) g_w2c[c] = 0.f;
  ms_back_project = now_ms() - t1;
}

void Raster::backward_features(const float* g_feat, float* g_features) {
  double t0 = now_ms();
  const int W = p.width, H = p.height;
  const int nth = std::max(1, p.threads);
#pragma omp parallel for schedule(dynamic, 64) num_threads(nth) if (n * std::max<int64_t>(f, 1) >= 16 * kParallelMin)
  for (int64_t i = 0; i < n; ++i) {
    float* out = g_features + static_cast<size_t>(i) * f;
    for (int64_t c = 0; c < f; ++c) out[c] = 0.f;
    if (!saved_w) continue;
    const int32_t* bb = bbox.data() + 4 * i;
    for (int32_t e = g_eoff[i]; e < g_eoff[i + 1]; ++e) {
      if (e_count[e] == 0) continue;
      const Tile tl = tile_of(e_tile[e], ntx, W, H);
      const Rect rc = rect_in(bb, tl);
      const float* wsrc = wbuf.data() + e_woff[e];
      const int rw = rc.x1 - rc.x0 + 1;
      for (int y = rc.y0; y <= rc.y1; ++y)
        for (int x = rc.x0; x <= rc.x1; ++x) {
          const float w = wsrc[(y - rc.y0) * rw + (x - rc.x0)];
          if (w == 0.f) continue;
          const float* gsrc = g_feat + (static_cast<size_t>(tl.y0 + y) * W + tl.x0 + x) * f;
#pragma omp simd
          for (int64_t c = 0; c < f; ++c) out[c] += w * gsrc[c];
        }
    }
  }
  ms_back_features = now_ms() - t0;
}

}  // namespace gsffcpu
