// Standalone timing of the cpu render kernels (no torch, no Python): loads a scene written
// by dump_scene.py, runs forward + backward REPS times with the given thread count and
// prints the min and median of the forward and backward compositing times (the kernels' own
// timers; "back" includes the feature backward), the lane count and checksums of the rgb
// and feature images and of the feature gradients, and the binning phase's minimum.
//
//   harness SCENE THREADS REPS [T_MIN [FEATURES]]
//
// With FEATURES > 0, that many random feature channels are rendered too (weights saved) and
// the feature backward runs; its time and the forward composite's are printed as well.
//
// Build one binary per version of render_cpu.cpp (see ab.sh) and alternate them: the
// compiler flags are those of gsffkit/engine/render/cpu_backend.py on an AVX-512 CPU.
#include "render_cpu.h"

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <vector>

using gsffcpu::Params;
using gsffcpu::Raster;

int main(int argc, char** argv) {
  if (argc < 4) {
    std::fprintf(stderr, "usage: %s SCENE THREADS REPS [T_MIN]\n", argv[0]);
    return 2;
  }
  std::FILE* fh = std::fopen(argv[1], "rb");
  if (!fh) {
    std::fprintf(stderr, "%s: cannot open\n", argv[1]);
    return 2;
  }
  int64_t hdr[3];
  float K[4];
  bool ok = std::fread(hdr, 8, 3, fh) == 3 && std::fread(K, 4, 4, fh) == 4;
  const int64_t n = hdr[0];
  std::vector<float> means(3 * n), ls(n), ol(n), col(3 * n), w2c(16);
  ok = ok && std::fread(means.data(), 4, 3 * n, fh) == static_cast<size_t>(3 * n) &&
       std::fread(ls.data(), 4, n, fh) == static_cast<size_t>(n) &&
       std::fread(ol.data(), 4, n, fh) == static_cast<size_t>(n) &&
       std::fread(col.data(), 4, 3 * n, fh) == static_cast<size_t>(3 * n) &&
       std::fread(w2c.data(), 4, 16, fh) == 16;
  std::fclose(fh);
  if (!ok) {
    std::fprintf(stderr, "%s: truncated scene file\n", argv[1]);
    return 2;
  }
  Params p;
  p.width = static_cast<int>(hdr[1]);
  p.height = static_cast<int>(hdr[2]);
  p.fx = K[0], p.fy = K[1], p.cx = K[2], p.cy = K[3];
  p.threads = std::atoi(argv[2]);
  const int reps = std::atoi(argv[3]);
  if (argc > 4) p.t_min = static_cast<float>(std::atof(argv[4]));
  const int64_t nf = argc > 5 ? std::atoi(argv[5]) : 0;
  const size_t px = static_cast<size_t>(p.width) * p.height;
  std::vector<float> rgb(3 * px), depth(px), alpha(px), g_rgb(3 * px), g_depth(px);
  std::vector<uint8_t> visible(n);
  std::vector<int32_t> touched(n), radii(n);
  std::vector<float> g_means(3 * n), g_ls(n), g_op(n), g_col(3 * n), g_w2c(16);
  std::vector<float> feats(n * nf), feat(px * nf), g_feat(px * nf), g_feats(n * nf);
  std::mt19937 rng(0);
  std::normal_distribution<float> normal;
  for (float& x : g_rgb) x = normal(rng);
  for (float& x : g_depth) x = normal(rng);
  for (float& x : feats) x = normal(rng);
  for (float& x : g_feat) x = normal(rng);
  Raster r;
  std::vector<double> fwd, bwd, bin;
  for (int i = 0; i < reps; ++i) {
    std::fill(visible.begin(), visible.end(), 0);
    std::fill(touched.begin(), touched.end(), 0);
    r.forward(p, n, nf, means.data(), ls.data(), ol.data(), col.data(), nf ? feats.data() : nullptr,
              w2c.data(), nullptr, rgb.data(), depth.data(), alpha.data(), nf ? feat.data() : nullptr,
              visible.data(), touched.data(), radii.data(), nf > 0);
    r.backward_geometry(means.data(), ls.data(), g_rgb.data(), g_depth.data(), nullptr,
                        g_means.data(), g_ls.data(), g_op.data(), g_col.data(), g_w2c.data(),
                        nullptr);
    if (nf) r.backward_features(g_feat.data(), g_feats.data());
    fwd.push_back(r.ms_composite);
    bin.push_back(r.ms_bin);
    bwd.push_back(r.ms_back_composite + r.ms_back_features);
  }
  std::sort(fwd.begin(), fwd.end());
  std::sort(bwd.begin(), bwd.end());
  std::sort(bin.begin(), bin.end());
  // HARNESS_DUMP=path writes every output of the last call (images, per-Gaussian counts and
  // gradients) for a bitwise comparison of two builds (cmp old.bin new.bin).
  if (const char* dump = std::getenv("HARNESS_DUMP")) {
    if (std::FILE* fo = std::fopen(dump, "wb")) {
      auto put = [&](const auto& v) { std::fwrite(v.data(), sizeof(v[0]), v.size(), fo); };
      put(rgb); put(depth); put(alpha); put(visible); put(touched); put(radii); put(feat);
      put(g_means); put(g_ls); put(g_op); put(g_col); put(g_feats);
      std::fclose(fo);
    }
  }
  double checksum = 0;
  for (float x : rgb) checksum += x;
  for (float x : feat) checksum += x;
  double gsum = 0;
  for (float x : g_feats) gsum += x;
  std::printf("composite min %.3f med %.3f | back min %.3f med %.3f | lanes %lld pairs %lld checksum %.6f gfeat %.6f | bin min %.3f\n",
              fwd[0], fwd[fwd.size() / 2], bwd[0], bwd[bwd.size() / 2],
              static_cast<long long>(r.lanes), static_cast<long long>(r.pairs), checksum, gsum, bin[0]);
  return 0;
}
