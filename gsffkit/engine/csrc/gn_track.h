// Normal equations of one Gauss-Newton iteration of the gn tracking solver (see
// gsffkit/engine/tracking/gn.py, whose torch code is the reference this kernel is tested
// against). One pass over the observed points: projection into the rendered model, nearest-
// pixel point-to-plane rows and bilinear photometric rows, Huber (IRLS) weights, and the
// accumulation of [J r]^T W [J r] in double -- without the per-point intermediate tensors
// the torch code builds (about 40 small ops per iteration).
#pragma once

#include <cstdint>

namespace gsffcpu {

struct GnParams {
  int width = 0, height = 0;                  // model level size
  float fx = 0, fy = 0, cx = 0, cy = 0;       // level intrinsics
  float w_depth = 0, w_color = 0;             // (1 - lambda_t) / sigma_d^2, lambda_t / sigma_c^2
  float sigma_depth = 1, sigma_color = 1;     // residual scales of the Huber weights
  float huber = 2, max_depth_residual = 1;    // Huber threshold (sigma units), outlier cut (m)
  bool color = false;                         // photometric rows (grey_grad, color_ok given)
  int threads = 1;
};

// points [P,3], obs_grey [P], obs_color_ok [P] (uint8), vert/normal [h,w,3], geo_ok [h,w]
// (uint8), grey_grad [3,h,w] (intensity, d/du, d/dv) and color_ok [h,w] or nullptr,
// depth_inv_scale [P] (1 / the point's depth-noise scale, whitening its point-to-plane row) or
// nullptr (all 1), M [4,4]
// row major (double; cast to float for the projection, as the reference does). Writes the
// symmetric 7x7 matrix A^T A (H = [:6,:6], g = [:6,6]) to ata and returns the number of
// valid point-to-plane rows. Sums run over fixed blocks of points and then the blocks in
// order, so the result does not depend on the thread count.
int64_t gn_normal_equations(const GnParams& q, int64_t n_points, const float* points,
                            const float* obs_grey, const uint8_t* obs_color_ok, const float* vert,
                            const float* normal, const uint8_t* geo_ok, const float* grey_grad,
                            const float* color_ok, const float* depth_inv_scale, const double* M,
                            double* ata);

// The geometric part of a model pyramid level from its (un-normalised, masked) depth: the
// vertex map at pixel centres, the trusted pixels (valid, and no 4-neighbour depth jump larger
// than rel_jump x depth within `dilate` pixels; rel_jump <= 0: all valid), the normals from
// central differences (cross product, unit, facing the camera) and where they exist (the
// 5-point stencil trusted, non-zero cross product). z and valid [h,w]; outputs vert and
// normal [h,w,3] (normal 0 where not ok), geo_ok and trusted [h,w]. As gn.py's _backproject,
// _smooth_depth and _normals, its test reference.
void gn_model_level(int width, int height, float fx, float fy, float cx, float cy, const float* z,
                    const uint8_t* valid, float rel_jump, int dilate, float* vert, float* normal,
                    uint8_t* geo_ok, uint8_t* trusted);

}  // namespace gsffcpu
