// See gn_track.h. Float32 per point (as the torch reference), double accumulation.
#include "gn_track.h"

#include "render_cpu.h"  // short_loop_threads

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

namespace gsffcpu {
namespace {

constexpr int64_t kBlock = 4096;  // points per partial sum (fixed: thread-count independent)
constexpr int kTri = 28;          // upper triangle of the 7x7 matrix

inline float huber_weight(float r, float k) {
  const float a = std::fabs(r);
  return a <= k ? 1.f : k / std::max(a, 1e-12f);
}

// w [J r]^T [J r] into the upper triangle s (row-major order of (i <= j)).
inline void accumulate(double* s, const float* J, float r, float w) {
  double v[7];
  for (int i = 0; i < 6; ++i) v[i] = J[i];
  v[6] = r;
  int k = 0;
  for (int i = 0; i < 7; ++i) {
    const double wi = w * v[i];
    for (int j = i; j < 7; ++j) s[k++] += wi * v[j];
  }
}

// The four taps of a bilinear sample of [h, w] planes at pixel-index coordinates (x, y)
// (pixel centres at integers), as grid_sample(align_corners=False) at u = x + 0.5. border:
// coordinates clamped into the image (padding_mode="border"); otherwise taps outside the
// image read 0 ("zeros"). Computed once per point and applied to every plane sampled there.
struct Bilinear {
  int w, h, x0, y0;
  float ax, ay;
  Bilinear(int w_, int h_, float x, float y, bool border) : w(w_), h(h_) {
    if (border) {
      x = std::min(std::max(x, 0.f), static_cast<float>(w - 1));
      y = std::min(std::max(y, 0.f), static_cast<float>(h - 1));
    }
    const float fx0 = std::floor(x), fy0 = std::floor(y);
    x0 = static_cast<int>(fx0);
    y0 = static_cast<int>(fy0);
    ax = x - fx0;
    ay = y - fy0;
  }
  float operator()(const float* img) const {
    auto at = [&](int xx, int yy) -> float {
      return (xx < 0 || yy < 0 || xx >= w || yy >= h) ? 0.f : img[static_cast<int64_t>(yy) * w + xx];
    };
    return at(x0, y0) * (1.f - ax) * (1.f - ay) + at(x0 + 1, y0) * ax * (1.f - ay) +
           at(x0, y0 + 1) * (1.f - ax) * ay + at(x0 + 1, y0 + 1) * ax * ay;
  }
};

// A Jacobian row [d, p x d] of the left increment (d / d delta of a residual whose gradient
// with respect to the point p is d).
inline void jacobian_row(const float* p, const float* d, float* J) {
  J[0] = d[0];
  J[1] = d[1];
  J[2] = d[2];
  J[3] = p[1] * d[2] - p[2] * d[1];
  J[4] = p[2] * d[0] - p[0] * d[2];
  J[5] = p[0] * d[1] - p[1] * d[0];
}

}  // namespace

int64_t gn_normal_equations(const GnParams& q, int64_t n_points, const float* points,
                            const float* obs_grey, const uint8_t* obs_color_ok, const float* vert,
                            const float* normal, const uint8_t* geo_ok, const float* grey_grad,
                            const float* color_ok, const float* depth_inv_scale, const double* M,
                            double* ata) {
  const int w = q.width, h = q.height;
  float R[9], t[3];
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) R[3 * i + j] = static_cast<float>(M[4 * i + j]);
    t[i] = static_cast<float>(M[4 * i + 3]);
  }
  const int64_t plane = static_cast<int64_t>(w) * h;
  const bool color = q.color && grey_grad != nullptr && color_ok != nullptr;
  const int64_t nblk = (n_points + kBlock - 1) / kBlock;
  std::vector<double> part(static_cast<size_t>(nblk) * kTri, 0.0);
  std::vector<int64_t> cnt(static_cast<size_t>(nblk), 0);
  const int nth = nblk > 1 ? short_loop_threads(std::max(1, q.threads)) : 1;
#pragma omp parallel for schedule(static) num_threads(nth) if (nblk > 1)
  for (int64_t b = 0; b < nblk; ++b) {
    double s[kTri] = {0};
    int64_t n_ok = 0;
    const int64_t i_end = std::min(n_points, (b + 1) * kBlock);
    for (int64_t i = b * kBlock; i < i_end; ++i) {
      const float* X = points + 3 * i;
      float p[3];
      for (int r = 0; r < 3; ++r) p[r] = (R[3 * r] * X[0] + R[3 * r + 1] * X[1] + R[3 * r + 2] * X[2]) + t[r];
      const float z = p[2], zs = std::max(z, 1e-6f);
      const float u = q.fx * p[0] / zs + q.cx, v = q.fy * p[1] / zs + q.cy;
      const bool inside = z > 1e-3f && u >= 0.f && u < static_cast<float>(w) && v >= 0.f &&
                          v < static_cast<float>(h);
      if (!inside) continue;
      // point-to-plane, nearest pixel
      const int64_t pix = static_cast<int64_t>(std::min(v, static_cast<float>(h - 1))) * w +
                          static_cast<int64_t>(std::min(u, static_cast<float>(w - 1)));
      if (geo_ok[pix]) {
        const float* n = normal + 3 * pix;
        const float* V = vert + 3 * pix;
        const float rg = (n[0] * (p[0] - V[0]) + n[1] * (p[1] - V[1])) + n[2] * (p[2] - V[2]);
        if (std::fabs(rg) < q.max_depth_residual) {
          // Whitened by the point's depth-noise scale (1 where no scales are given).
          const float is = depth_inv_scale != nullptr ? depth_inv_scale[i] : 1.f;
          float J[6];
          jacobian_row(p, n, J);
          for (float& j : J) j *= is;
          const float rw = rg * is;
          accumulate(s, J, rw, huber_weight(rw / q.sigma_depth, q.huber) * q.w_depth);
          ++n_ok;
        }
      }
      // photometric, bilinear at (u - 0.5, v - 0.5) in pixel indices
      if (color && obs_color_ok[i]) {
        const float x = u - 0.5f, y = v - 0.5f;
        if (Bilinear(w, h, x, y, false)(color_ok) > 0.999f) {
          const Bilinear tap(w, h, x, y, true);
          const float g = tap(grey_grad), gu = tap(grey_grad + plane), gv = tap(grey_grad + 2 * plane);
          const float rc = g - obs_grey[i];
          const float a[3] = {gu * q.fx / zs, gv * q.fy / zs, -(gu * q.fx * p[0] + gv * q.fy * p[1]) / (zs * zs)};
          float J[6];
          jacobian_row(p, a, J);
          accumulate(s, J, rc, huber_weight(rc / q.sigma_color, q.huber) * q.w_color);
        }
      }
    }
    std::copy(s, s + kTri, part.begin() + b * kTri);
    cnt[b] = n_ok;
  }
  double s[kTri] = {0};
  int64_t n_ok = 0;
  for (int64_t b = 0; b < nblk; ++b) {
    for (int k = 0; k < kTri; ++k) s[k] += part[b * kTri + k];
    n_ok += cnt[b];
  }
  int k = 0;
  for (int i = 0; i < 7; ++i)
    for (int j = i; j < 7; ++j, ++k) ata[7 * i + j] = ata[7 * j + i] = s[k];
  return n_ok;
}

void gn_model_level(int width, int height, float fx, float fy, float cx, float cy, const float* z,
                    const uint8_t* valid, float rel_jump, int dilate, float* vert, float* normal,
                    uint8_t* geo_ok, uint8_t* trusted) {
  const int w = width, h = height;
  const int64_t np = static_cast<int64_t>(w) * h;
  auto zz = [&](int64_t i) { return valid[i] ? z[i] : 0.f; };
  uint8_t* const smooth = trusted;
  std::memcpy(smooth, valid, static_cast<size_t>(np));
  if (rel_jump > 0.f) {
    std::vector<uint8_t> bad(np, 0);
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x) {
        const int64_t i = static_cast<int64_t>(y) * w + x;
        const float zi = zz(i);
        float jump = 0.f;
        if (x > 0) jump = std::max(jump, std::fabs(zi - zz(i - 1)));
        if (x + 1 < w) jump = std::max(jump, std::fabs(zz(i + 1) - zi));
        if (y > 0) jump = std::max(jump, std::fabs(zi - zz(i - w)));
        if (y + 1 < h) jump = std::max(jump, std::fabs(zz(i + w) - zi));
        bad[i] = valid[i] && jump > rel_jump * std::max(zi, 1e-6f);
      }
    const int d = std::max(0, dilate);
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x) {
        bool any = false;
        for (int yy = std::max(0, y - d); yy <= std::min(h - 1, y + d) && !any; ++yy)
          for (int xx = std::max(0, x - d); xx <= std::min(w - 1, x + d); ++xx)
            if (bad[static_cast<int64_t>(yy) * w + xx]) { any = true; break; }
        const int64_t i = static_cast<int64_t>(y) * w + x;
        smooth[i] = valid[i] && !any;
      }
  }
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      const int64_t i = static_cast<int64_t>(y) * w + x;
      const float zi = z[i];
      vert[3 * i] = ((static_cast<float>(x) + 0.5f) - cx) / fx * zi;
      vert[3 * i + 1] = ((static_cast<float>(y) + 0.5f) - cy) / fy * zi;
      vert[3 * i + 2] = zi;
    }
  std::memset(normal, 0, sizeof(float) * 3 * np);
  std::memset(geo_ok, 0, static_cast<size_t>(np));
  for (int y = 1; y + 1 < h; ++y)
    for (int x = 1; x + 1 < w; ++x) {
      const int64_t i = static_cast<int64_t>(y) * w + x;
      if (!(smooth[i] && smooth[i + 1] && smooth[i - 1] && smooth[i + w] && smooth[i - w])) continue;
      float dx[3], dy[3];
      for (int c = 0; c < 3; ++c) {
        dx[c] = vert[3 * (i + 1) + c] - vert[3 * (i - 1) + c];
        dy[c] = vert[3 * (i + w) + c] - vert[3 * (i - w) + c];
      }
      float n[3] = {dx[1] * dy[2] - dx[2] * dy[1], dx[2] * dy[0] - dx[0] * dy[2], dx[0] * dy[1] - dx[1] * dy[0]};
      const float norm = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
      if (!(norm > 0.f)) continue;
      const float inv = std::max(norm, 1e-12f);
      for (float& v : n) v /= inv;
      const float* V = vert + 3 * i;
      if (n[0] * V[0] + n[1] * V[1] + n[2] * V[2] > 0.f)
        for (float& v : n) v = -v;
      for (int c = 0; c < 3; ++c) normal[3 * i + c] = n[c];
      geo_ok[i] = 1;
    }
}

}  // namespace gsffcpu
