// Compiled CPU rasterizer for isotropic Gaussians: projection, tile binning, compositing and
// the hand-written backward. The math is the one spelled out in gsffkit/engine/render/api.py.
// Plain C++ (no torch headers): the Python side owns every tensor and passes raw pointers.
#pragma once

#include <cstdint>
#include <vector>

namespace gsffcpu {

// Threads for a kernel's parallel regions: nth on an idle machine, 1 when other runnable
// tasks already fill every CPU (Linux /proc/loadavg; elsewhere always nth).
int short_loop_threads(int nth);

constexpr int kTile = 16;       // internal tile edge (two 8-lane halves per row)
constexpr int kProj = 16;       // floats per projected Gaussian (one cache line)
constexpr int kEntryGrad = 10;  // dr dg db dz dopacity du dv da db dc per (Gaussian, tile)

struct Params {
  int width = 0, height = 0;
  float fx = 0, fy = 0, cx = 0, cy = 0;
  float near_plane = 0.01f, far_plane = 100.f, eps2d = 0.3f, sigma = 3.f;
  float alpha_min = 1.f / 255.f, alpha_max = 0.99f, t_min = 1e-4f;
  float bg[3] = {0, 0, 0};
  int threads = 1;
};

// State of one render call, kept between forward and backward.
struct Raster {
  Params p;
  int64_t n = 0;
  int64_t f = 0;
  int ntx = 0, nty = 0;
  std::vector<float> proj;          // [n, kProj]: u v a b c z opacity r g b
  std::vector<int32_t> bbox;        // [n, 4]: px0 py0 px1 py1 (inclusive pixel range)
  std::vector<int32_t> tile_off;    // [tiles + 1]
  std::vector<int32_t> tile_g;      // [E] Gaussian index, depth-sorted per tile
  std::vector<int32_t> tile_e;      // [E] entry id (entries numbered per Gaussian)
  std::vector<int32_t> g_eoff;      // [n + 1] entries of Gaussian g: [g_eoff[g], g_eoff[g+1])
  std::vector<int64_t> e_woff;      // [E + 1] offsets into wbuf by tile-list index (feature backward only)
  std::vector<float> wbuf;          // blend weight per (entry, pixel of its rect)
  std::vector<int32_t> e_pos;       // [E] tile-list index of an entry
  // Per tile-list index (the order the tile loops write them in: each tile's slots are
  // contiguous, so two threads never write one cache line except at tile boundaries).
  std::vector<int32_t> k_count;     // [E] pixels where the entry's Gaussian was blended
  std::vector<uint8_t> k_vis;       // [E] blended there with T > 0.5 somewhere
  std::vector<float> t_final;       // [H * W]
  std::vector<int32_t> stop_at;     // [H * W] tile-list index where the pixel stopped, or INT32_MAX
  std::vector<int32_t> tile_kmax;   // [tiles] last tile-list index blended in the tile (or start - 1)
  // Scratch kept as members so that a reused Raster (the Python side keeps a small pool)
  // allocates nothing: fresh multi-megabyte vectors cost hundreds of page faults per call.
  std::vector<int32_t> ntiles_g, order, sort_tmp, cursor;
  std::vector<uint32_t> sort_k, sort_ktmp;
  std::vector<float> zkey, eg;
  std::vector<float> eg_feat;       // [E, min(f, 128) rounded up to 16] feature-gradient sums per entry, one pass of channels at a time
  // Per-thread lists of the forward's feature pass for f > 32: per pixel of the tile, the
  // Gaussians blended there and their weights, in tile-list order.
  struct FeatLists {
    std::vector<int32_t> g;
    std::vector<float> w;
  };
  std::vector<FeatLists> feat_lists;
  std::vector<float> feat_scratch;  // per-thread tile buffers: the forward's [16 x 16, f] sums (f <= 32), the backward's [16 x 16, 16] copy of g_feat
  // Pose: W0 (the camera's world_to_cam), the optional delta's E = se3_exp(delta) and its
  // Jacobian, and the effective W = E W0 the kernels use.
  bool has_pose = false;
  float w0[16] = {0}, w_eff[16] = {0};
  double pose_E[16] = {0};
  double pose_J[6][16] = {{0}};
  int64_t pairs = 0;                // candidate (Gaussian, pixel) pairs: rect areas
  int64_t lanes = 0;                // lanes the forward composite evaluates (16 per entry row)
  bool saved_w = false;
  // Wall times of the last calls in milliseconds: projection, binning, compositing (forward),
  // compositing backward, projection backward (incl. reduction), feature backward.
  double ms_project = 0, ms_bin = 0, ms_composite = 0, ms_back_composite = 0,
         ms_back_project = 0, ms_back_features = 0;

  // Forward. Inputs: means [n,3], log_scales [n], opacity_logits [n], colors [n,3],
  // features [n,f] or nullptr, w2c0 [4,4] row major, pose_delta [6] (double, rho theta) or
  // nullptr: the pose used is se3_exp(pose_delta) @ w2c0. Outputs: rgb [H,W,3], depth [H,W],
  // alpha [H,W], feat [H,W,f] (every pixel written) or nullptr, visible [n] uint8 (zeroed),
  // touched [n] int32 (zeroed), radii [n] int32.
  void forward(const Params& params, int64_t n_, int64_t f_, const float* means,
               const float* log_scales, const float* opacity_logits, const float* colors,
               const float* features, const float* w2c0, const double* pose_delta, float* rgb,
               float* depth, float* alpha,
               float* feat, uint8_t* visible, int32_t* touched, int32_t* radii, bool save_w);

  // Geometry backward (rgb, depth, alpha upstream; any may be nullptr = zero). Outputs are
  // overwritten: g_means [n,3], g_log_scales [n], g_opacity_logits [n], g_colors [n,3],
  // g_w2c0 [4,4], g_pose_delta [6] (written only when the forward had a pose delta; may be
  // nullptr).
  void backward_geometry(const float* means, const float* log_scales, const float* g_rgb,
                         const float* g_depth, const float* g_alpha, float* g_means,
                         float* g_log_scales, float* g_opacity_logits, float* g_colors,
                         float* g_w2c0, float* g_pose_delta);

  // Feature backward: g_features [n,f] overwritten from g_feat [H,W,f].
  void backward_features(const float* g_feat, float* g_features);
};

}  // namespace gsffcpu
