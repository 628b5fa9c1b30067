// Python bindings of the CPU rasterizer. Only pybind11 (no torch headers, so the build takes
// seconds): the Python side passes data pointers of contiguous float32/int32/uint8 CPU tensors
// that it keeps alive across the call.
#include <pybind11/pybind11.h>

#include <cstdint>
#include <cstdlib>
#include <map>
#include <memory>
#include <mutex>
#include <new>

#include "gn_track.h"
#include "render_cpu.h"

namespace py = pybind11;
using gsffcpu::Params;
using gsffcpu::Raster;

namespace {

template <typename T>
T* ptr(std::uintptr_t a) {
  return reinterpret_cast<T*>(a);
}

// Large output buffers (the feature image) that come back for reuse when their tensor dies.
// glibc maps every allocation above its mmap threshold (adaptive, at most 32 MB) fresh and
// unmaps it on free, so without the pool a large feature image (e.g. 320x240 x 132 channels,
// 40 MB) would be page-faulted in again by every render. The Python side
// wraps a block with torch.frombuffer, which holds the block object until the tensor's
// storage is freed; the block's destructor then puts the memory here. At most kPoolMaxBytes
// wait here; beyond that blocks are freed.
constexpr size_t kPoolMaxBytes = size_t(1) << 30;

struct BlockPool {
  std::mutex m;
  std::multimap<size_t, void*> free_blocks;  // by size in bytes
  size_t held = 0;

  void* take(size_t bytes) {
    {
      std::lock_guard<std::mutex> lock(m);
      auto it = free_blocks.find(bytes);
      if (it != free_blocks.end()) {
        void* p = it->second;
        free_blocks.erase(it);
        held -= bytes;
        return p;
      }
    }
    void* p = std::aligned_alloc(64, (bytes + 63) / 64 * 64);
    if (!p) throw std::bad_alloc();
    return p;
  }

  size_t release() {  // frees every waiting block; returns the bytes freed
    std::lock_guard<std::mutex> lock(m);
    for (auto& kv : free_blocks) std::free(kv.second);
    free_blocks.clear();
    const size_t freed = held;
    held = 0;
    return freed;
  }

  void give(void* p, size_t bytes) {
    std::lock_guard<std::mutex> lock(m);
    if (held + bytes > kPoolMaxBytes) {
      std::free(p);
      return;
    }
    free_blocks.emplace(bytes, p);
    held += bytes;
  }
};

BlockPool& block_pool() {
  static BlockPool* pool = new BlockPool();  // never destroyed: blocks may die at exit
  return *pool;
}

struct PooledBlock {
  float* data;
  size_t count;  // floats
  explicit PooledBlock(size_t n)
      : data(static_cast<float*>(block_pool().take(n * sizeof(float)))), count(n) {}
  ~PooledBlock() { block_pool().give(data, count * sizeof(float)); }
  PooledBlock(const PooledBlock&) = delete;
  PooledBlock& operator=(const PooledBlock&) = delete;
};

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "gsffkit compiled CPU Gaussian rasterizer";
  py::class_<PooledBlock>(m, "PooledBlock", py::buffer_protocol(), py::module_local())
      .def(py::init<size_t>())
      .def_buffer([](PooledBlock& b) {
        return py::buffer_info(b.data, sizeof(float), py::format_descriptor<float>::format(), 1,
                               {static_cast<py::ssize_t>(b.count)}, {sizeof(float)});
      });
  m.def("pooled_bytes", []() {
    std::lock_guard<std::mutex> lock(block_pool().m);
    return block_pool().held;
  });
  m.def("release_pooled", []() { return block_pool().release(); });
  m.attr("ABI") = 3;
  // module_local: builds for two instruction sets can be loaded in one process (the tests do).
  py::class_<gsffcpu::GnParams>(m, "GnParams", py::module_local())
      .def(py::init<>())
      .def_readwrite("width", &gsffcpu::GnParams::width)
      .def_readwrite("height", &gsffcpu::GnParams::height)
      .def_readwrite("fx", &gsffcpu::GnParams::fx)
      .def_readwrite("fy", &gsffcpu::GnParams::fy)
      .def_readwrite("cx", &gsffcpu::GnParams::cx)
      .def_readwrite("cy", &gsffcpu::GnParams::cy)
      .def_readwrite("w_depth", &gsffcpu::GnParams::w_depth)
      .def_readwrite("w_color", &gsffcpu::GnParams::w_color)
      .def_readwrite("sigma_depth", &gsffcpu::GnParams::sigma_depth)
      .def_readwrite("sigma_color", &gsffcpu::GnParams::sigma_color)
      .def_readwrite("huber", &gsffcpu::GnParams::huber)
      .def_readwrite("max_depth_residual", &gsffcpu::GnParams::max_depth_residual)
      .def_readwrite("color", &gsffcpu::GnParams::color)
      .def_readwrite("threads", &gsffcpu::GnParams::threads);
  m.def(
      "gn_normal_equations",
      [](const gsffcpu::GnParams& q, int64_t n, std::uintptr_t points, std::uintptr_t obs_grey,
         std::uintptr_t obs_color_ok, std::uintptr_t vert, std::uintptr_t normal,
         std::uintptr_t geo_ok, std::uintptr_t grey_grad, std::uintptr_t color_ok,
         std::uintptr_t depth_inv_scale, std::uintptr_t M, std::uintptr_t ata) {
        return gsffcpu::gn_normal_equations(
            q, n, ptr<const float>(points), ptr<const float>(obs_grey),
            ptr<const uint8_t>(obs_color_ok), ptr<const float>(vert), ptr<const float>(normal),
            ptr<const uint8_t>(geo_ok), ptr<const float>(grey_grad), ptr<const float>(color_ok),
            ptr<const float>(depth_inv_scale), ptr<const double>(M), ptr<double>(ata));
      },
      py::call_guard<py::gil_scoped_release>());
  m.def(
      "gn_model_level",
      [](int w, int h, float fx, float fy, float cx, float cy, std::uintptr_t z,
         std::uintptr_t valid, float rel_jump, int dilate, std::uintptr_t vert,
         std::uintptr_t normal, std::uintptr_t geo_ok, std::uintptr_t trusted) {
        gsffcpu::gn_model_level(w, h, fx, fy, cx, cy, ptr<const float>(z),
                                ptr<const uint8_t>(valid), rel_jump, dilate, ptr<float>(vert),
                                ptr<float>(normal), ptr<uint8_t>(geo_ok), ptr<uint8_t>(trusted));
      },
      py::call_guard<py::gil_scoped_release>());
  py::class_<Params>(m, "Params", py::module_local())
      .def(py::init<>())
      .def_readwrite("width", &Params::width)
      .def_readwrite("height", &Params::height)
      .def_readwrite("fx", &Params::fx)
      .def_readwrite("fy", &Params::fy)
      .def_readwrite("cx", &Params::cx)
      .def_readwrite("cy", &Params::cy)
      .def_readwrite("near_plane", &Params::near_plane)
      .def_readwrite("far_plane", &Params::far_plane)
      .def_readwrite("eps2d", &Params::eps2d)
      .def_readwrite("sigma", &Params::sigma)
      .def_readwrite("alpha_min", &Params::alpha_min)
      .def_readwrite("alpha_max", &Params::alpha_max)
      .def_readwrite("t_min", &Params::t_min)
      .def_readwrite("threads", &Params::threads)
      .def("set_background", [](Params& p, float r, float g, float b) {
        p.bg[0] = r;
        p.bg[1] = g;
        p.bg[2] = b;
      });
  py::class_<Raster, std::shared_ptr<Raster>>(m, "Raster", py::module_local())
      .def(py::init<>())
      .def_readonly("pairs", &Raster::pairs)
      .def_readonly("lanes", &Raster::lanes)
      .def_property_readonly("timings_ms",
                             [](const Raster& r) {
                               py::dict d;
                               d["project"] = r.ms_project;
                               d["bin"] = r.ms_bin;
                               d["composite"] = r.ms_composite;
                               d["back_composite"] = r.ms_back_composite;
                               d["back_project"] = r.ms_back_project;
                               d["back_features"] = r.ms_back_features;
                               return d;
                             })
      .def_property_readonly("tile_pairs",
                             [](const Raster& r) { return static_cast<int64_t>(r.tile_g.size()); })
      .def_property_readonly(
          "saved_bytes",
          [](const Raster& r) {
            return static_cast<int64_t>(r.proj.size() * 4 + r.bbox.size() * 4 +
                                        r.tile_g.size() * 12 + r.e_pos.size() * 4 + r.g_eoff.size() * 4 +
                                        r.e_woff.size() * 8 + r.wbuf.size() * 4 +
                                        r.t_final.size() * 4 + r.stop_at.size() * 4);
          })
      .def(
          "forward",
          [](Raster& r, const Params& p, int64_t n, int64_t f, std::uintptr_t means,
             std::uintptr_t log_scales, std::uintptr_t opacity_logits, std::uintptr_t colors,
             std::uintptr_t features, std::uintptr_t w2c0, std::uintptr_t pose_delta,
             std::uintptr_t rgb, std::uintptr_t depth,
             std::uintptr_t alpha, std::uintptr_t feat, std::uintptr_t visible,
             std::uintptr_t touched, std::uintptr_t radii, bool save_w) {
            r.forward(p, n, f, ptr<const float>(means), ptr<const float>(log_scales),
                      ptr<const float>(opacity_logits), ptr<const float>(colors),
                      ptr<const float>(features), ptr<const float>(w2c0),
                      ptr<const double>(pose_delta), ptr<float>(rgb),
                      ptr<float>(depth), ptr<float>(alpha), ptr<float>(feat),
                      ptr<uint8_t>(visible), ptr<int32_t>(touched), ptr<int32_t>(radii), save_w);
          },
          py::call_guard<py::gil_scoped_release>())
      .def(
          "backward_geometry",
          [](Raster& r, std::uintptr_t means, std::uintptr_t log_scales,
             std::uintptr_t g_rgb, std::uintptr_t g_depth, std::uintptr_t g_alpha,
             std::uintptr_t g_means, std::uintptr_t g_log_scales, std::uintptr_t g_opacity,
             std::uintptr_t g_colors, std::uintptr_t g_w2c0, std::uintptr_t g_pose_delta) {
            r.backward_geometry(ptr<const float>(means), ptr<const float>(log_scales),
                                ptr<const float>(g_rgb),
                                ptr<const float>(g_depth), ptr<const float>(g_alpha),
                                ptr<float>(g_means), ptr<float>(g_log_scales),
                                ptr<float>(g_opacity), ptr<float>(g_colors), ptr<float>(g_w2c0),
                                ptr<float>(g_pose_delta));
          },
          py::call_guard<py::gil_scoped_release>())
      .def(
          "backward_features",
          [](Raster& r, std::uintptr_t g_feat, std::uintptr_t g_features) {
            r.backward_features(ptr<const float>(g_feat), ptr<float>(g_features));
          },
          py::call_guard<py::gil_scoped_release>());
}
