// Bindings for perm/model/perm.h: the assembled Perm model. Exposed as perm._perm.PermModel; the package's
// perm.model.Model adds the default head and file conveniences. One call at a time per model (a mutex),
// with the GIL released, so Blender's UI thread and worker threads can share a model safely.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <functional>
#include <memory>
#include <mutex>

#include "bind_fit_common.h"
#include "bindings.h"
#include "perm/codec.h"
#include "perm/fit/fit3d.h"
#include "perm/fit/image_fit_model.h"
#include "perm/memory.h"
#include "perm/model/perm.h"
#include "perm/scalp.h"

namespace perm::py {
namespace {

using model::PermModel;
using FArray = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>;

using Clock = std::chrono::steady_clock;
double ms_since(Clock::time_point t0) { return std::chrono::duration<double, std::milli>(Clock::now() - t0).count(); }

// Output buffers that no result holds any more, kept for the model's next calls: a result handed to Python
// owns its buffer until Python drops it, and then the buffer comes back here instead of being freed, so the
// next call writes into warm pages (fresh pages cost a page fault each, ~1 s per 100 MB on the dev VMs;
// glibc maps every buffer over 32 MB afresh). At most kKeep of each kind, so memory stays bounded: at 100k
// strands x 100 points one buffer is 120 MB.
struct OutputPool {
  static constexpr size_t kKeep = 2;
  std::mutex mutex;
  std::vector<Strands> strands;             // generate()'s strands
  std::vector<std::vector<float>> arrays;   // generate_points()' default arrays

  template <class T, class Cap>
  static T take_from(std::vector<T>& from, size_t want, Cap cap) {
    // The smallest buffer that holds `want` floats, else the largest (growing it faults fewer fresh pages).
    std::ptrdiff_t fit = -1, largest = -1;
    for (size_t i = 0; i < from.size(); ++i) {
      const size_t c = cap(from[i]);
      if (c >= want && (fit < 0 || c < cap(from[size_t(fit)]))) fit = std::ptrdiff_t(i);
      if (largest < 0 || c > cap(from[size_t(largest)])) largest = std::ptrdiff_t(i);
    }
    const std::ptrdiff_t pick = fit >= 0 ? fit : largest;
    if (pick < 0) return T{};
    T t = std::move(from[size_t(pick)]);
    from.erase(from.begin() + pick);
    return t;
  }
  template <class T>
  static void give_to(std::vector<T>& to, T&& t) {
    if (to.size() >= kKeep) to.erase(to.begin());  // the oldest goes
    to.push_back(std::move(t));
  }
  Strands take_strands(size_t want) {
    std::lock_guard<std::mutex> lock(mutex);
    return take_from(strands, want, [](const Strands& x) { return x.points.capacity(); });
  }
  std::vector<float> take_array(size_t want) {
    std::lock_guard<std::mutex> lock(mutex);
    return take_from(arrays, want, [](const std::vector<float>& x) { return x.capacity(); });
  }
  void give(Strands&& s) noexcept {
    if (s.points.capacity() == 0) return;
    try {
      std::lock_guard<std::mutex> lock(mutex);
      give_to(strands, std::move(s));
    } catch (...) {  // a buffer that cannot be kept is freed
    }
  }
  void give(std::vector<float>&& a) noexcept {
    if (a.capacity() == 0) return;
    try {
      std::lock_guard<std::mutex> lock(mutex);
      give_to(arrays, std::move(a));
    } catch (...) {
    }
  }
  void clear() {
    std::lock_guard<std::mutex> lock(mutex);
    strands.clear();
    arrays.clear();
  }
};

struct ModelHandle {
  std::unique_ptr<PermModel> model;
  std::shared_ptr<Head> head;
  std::mutex mutex;
  std::shared_ptr<OutputPool> pool = std::make_shared<OutputPool>();
};
using HandlePtr = std::shared_ptr<ModelHandle>;

nn::Tensor tensor_from(pyb::handle obj, const char* name) {
  auto a = FArray::ensure(obj);
  if (!a) throw pyb::type_error(std::string(name) + ": expected an array of numbers");
  if (a.ndim() > 4) throw pyb::value_error(std::string(name) + ": at most 4 dimensions");
  nn::Shape s(a.shape(), a.shape() + a.ndim());
  nn::Tensor t(s);
  if (t.numel()) std::memcpy(t.data(), a.data(), sizeof(float) * t.numel());
  return t;
}

pyb::array_t<float> numpy_from(const nn::Tensor& t, int drop_leading = 0) {
  std::vector<pyb::ssize_t> shape(t.shape().begin() + drop_leading, t.shape().end());
  pyb::array_t<float> a(shape);
  if (t.numel()) std::memcpy(a.mutable_data(), t.data(), sizeof(float) * t.numel());
  return a;
}

// What generate() hands to Python. `strands` are moved out of the model (no copy) and belong to this result
// alone: later calls on the model never change them. When Python drops the result (and every view of its
// strands), its buffer goes back to the model's pool for reuse. The rest are copies (small).
struct GenerateResult {
  Strands strands, guide_strands;
  std::vector<int32_t> kept;
  nn::Tensor texture, guide_texture, mask;
  model::FilterReport report;
  std::map<std::string, double> timings;
  bool branches_concurrent = false;
  std::weak_ptr<OutputPool> pool;  // weak: a result may outlive its model
  GenerateResult() = default;
  GenerateResult(const GenerateResult&) = delete;
  GenerateResult& operator=(const GenerateResult&) = delete;
  ~GenerateResult() {
    if (auto p = pool.lock()) p->give(std::move(strands));
  }
};

// generate_points()' default array: a pooled buffer whose owner goes with the numpy array (its capsule).
struct PooledArray {
  std::vector<float> data;
  std::weak_ptr<OutputPool> pool;
  ~PooledArray() {
    if (auto p = pool.lock()) p->give(std::move(data));
  }
};

HandlePtr make_handle(PermModel&& m, std::shared_ptr<Head> head) {
  if (!head) throw pyb::value_error("head: a perm.Head is required (the guide roots are ray cast on it)");
  auto h = std::make_shared<ModelHandle>();
  h->model = std::make_unique<PermModel>(std::move(m));
  h->head = std::move(head);
  h->model->set_head(*h->head);
  return h;
}


}  // namespace

void bind_model(pyb::module_& m) {
  pyb::class_<GenerateResult, std::shared_ptr<GenerateResult>>(m, "PermOutput",
      PERM_DOC(model, PermOutput))
      .def_readonly("strands", &GenerateResult::strands, PERM_DOC(PermOutput, strands))
      .def_readonly("guide_strands", &GenerateResult::guide_strands, PERM_DOC(PermOutput, guide_strands))
      .def_property_readonly("kept", [](const GenerateResult& r) { return pyb::array_t<int32_t>(pyb::ssize_t(r.kept.size()), r.kept.data()); },
                             PERM_DOC(PermOutput, kept))
      .def_property_readonly("texture", [](const GenerateResult& r) { return numpy_from(r.texture, 1); },
                             PERM_DOC(PermOutput, texture))
      .def_property_readonly("guide_texture", [](const GenerateResult& r) { return numpy_from(r.guide_texture, 1); },
                             PERM_DOC(PermOutput, guide_texture))
      .def_property_readonly("mask", [](const GenerateResult& r) { return numpy_from(r.mask, 1); },
                             PERM_DOC(PermOutput, mask))
      .def_property_readonly("report", [](const GenerateResult& r) {
            pyb::dict d;
            d["roots"] = r.report.roots;
            d["kept"] = r.report.kept;
            d["bald"] = r.report.bald;
            d["short"] = r.report.short_strands;
            return d;
          }, PERM_DOC(PermOutput, report))
      .def_readonly("timings", &GenerateResult::timings,
                    PERM_DOC(PermOutput, timings))
      .def_readonly("branches_concurrent", &GenerateResult::branches_concurrent,
                    PERM_DOC(PermOutput, branches_concurrent));

  pyb::class_<ModelHandle, HandlePtr>(m, "PermModel", PERM_DOC(model, PermModel))
      .def_static("load", [](const std::string& path, std::shared_ptr<Head> head) {
            std::unique_ptr<PermModel> mm;
            {
              pyb::gil_scoped_release rel;
              mm = std::make_unique<PermModel>(PermModel::load(path));
            }
            return make_handle(std::move(*mm), std::move(head));
          }, pyb::arg("path"), pyb::arg("head"), PERM_DOC(PermModel, load))
      .def_static("random", [](const std::string& config, uint64_t seed, const StrandCodec& codec, std::shared_ptr<Head> head) {
            std::unique_ptr<PermModel> mm;
            {
              pyb::gil_scoped_release rel;
              mm = std::make_unique<PermModel>(!config.empty() && config[0] == '{'
                                                   ? model::PermConfig::from_json(config, "config")
                                                   : model::config_by_name(config));
              mm->init(seed, codec);
            }
            return make_handle(std::move(*mm), std::move(head));
          }, pyb::arg("config"), pyb::arg("seed"), pyb::arg("codec"), pyb::arg("head"),
          PERM_DOC(PermModel, random))
      .def("save", [](ModelHandle& h, const std::string& path, const std::map<std::string, std::string>& meta) {
            pyb::gil_scoped_release rel;
            std::lock_guard<std::mutex> lock(h.mutex);
            h.model->save(path, meta);
          }, pyb::arg("path"), pyb::arg("metadata") = std::map<std::string, std::string>{},
          PERM_DOC(PermModel, save))
      .def("set_head", [](ModelHandle& h, std::shared_ptr<Head> head) {
            if (!head) throw pyb::value_error("head: expected a perm.Head");
            pyb::gil_scoped_release rel;
            std::lock_guard<std::mutex> lock(h.mutex);
            h.model->set_head(*head);
            h.head = head;
          }, pyb::arg("head"), PERM_DOC(PermModel, set_head))
      .def_property(
          "grad_enabled", [](ModelHandle& h) { return h.model->grad_enabled(); },
          [](ModelHandle& h, bool on) {
            std::lock_guard<std::mutex> lock(h.mutex);
            h.model->set_grad_enabled(on);
          },
          PERM_DOC(PermModel, grad_enabled))
      .def_property(
          "residual_bf16", [](ModelHandle& h) { return h.model->residual_bf16(); },
          [](ModelHandle& h, bool on) {
            std::lock_guard<std::mutex> lock(h.mutex);
            h.model->set_residual_bf16(on);
          },
          PERM_DOC(PermModel, residual_bf16))
      .def_property_readonly("config_json", [](ModelHandle& h) { return h.model->config().to_json(); })
      .def_property_readonly("metadata", [](ModelHandle& h) { return h.model->metadata(); })
      .def_property_readonly("name", [](ModelHandle& h) { return h.model->config().name; })
      .def_property_readonly("w_dim", [](ModelHandle& h) { return h.model->config().guide.w_dim; })
      .def_property_readonly("z_dim", [](ModelHandle& h) { return h.model->config().guide.z_dim; })
      .def_property_readonly("theta_ws", [](ModelHandle& h) { return h.model->config().theta_ws(); })
      .def_property_readonly("beta_ws", [](ModelHandle& h) { return h.model->config().beta_ws(); })
      .def_property_readonly("guide_resolution", [](ModelHandle& h) { return h.model->config().guide_resolution(); })
      .def_property_readonly("texture_resolution", [](ModelHandle& h) { return h.model->config().texture_resolution(); })
      .def_property_readonly("guide_misses", [](ModelHandle& h) { return h.model->guide_misses(); })
      .def_property_readonly("codec", [](ModelHandle& h) { return h.model->codec(); }, PERM_DOC(PermModel, codec))
      .def("parameter_counts", [](ModelHandle& h) { return h.model->parameter_counts(); },
           PERM_DOC(PermModel, parameter_counts))
      .def("map", [](ModelHandle& h, pyb::handle z) {
            nn::Tensor t = tensor_from(z, "z");
            nn::Tensor out;
            {
              pyb::gil_scoped_release rel;
              std::lock_guard<std::mutex> lock(h.mutex);
              out = h.model->map(t);
            }
            return numpy_from(out);
          }, pyb::arg("z"), PERM_DOC(PermModel, map))
      .def("theta_avg", [](ModelHandle& h) { return numpy_from(h.model->theta_avg()); }, PERM_DOC(PermModel, theta_avg))
      .def("beta_avg", [](ModelHandle& h) { return numpy_from(h.model->beta_avg()); }, PERM_DOC(PermModel, beta_avg))
      .def("sample_theta", [](ModelHandle& h, uint64_t seed, float psi) {
            nn::Tensor out;
            {
              pyb::gil_scoped_release rel;
              std::lock_guard<std::mutex> lock(h.mutex);
              out = h.model->sample_theta(seed, psi);
            }
            return numpy_from(out);
          }, pyb::arg("seed"), pyb::arg("truncation") = 1.f, PERM_DOC(PermModel, sample_theta))
      .def("sample_beta", [](ModelHandle& h, uint64_t seed, pyb::object theta) {
            if (theta.is_none()) {
              std::lock_guard<std::mutex> lock(h.mutex);
              return numpy_from(h.model->sample_beta(seed));
            }
            nn::Tensor t = tensor_from(theta, "theta"), out;
            {
              pyb::gil_scoped_release rel;
              std::lock_guard<std::mutex> lock(h.mutex);
              out = h.model->sample_beta(seed, t);
            }
            return numpy_from(out);
          }, pyb::arg("seed"), pyb::arg("theta") = pyb::none(),
          PERM_DOC(PermModel, sample_beta))
      .def("beta_rejection", [](ModelHandle& h) -> pyb::object {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (!h.model->priors().has_beta_rejection()) return pyb::none();
            const auto& r = h.model->priors().beta_rejection();
            pyb::dict d;
            d["max_share"] = r.max_share;
            d["margin"] = r.margin;
            d["min_length"] = r.min_length;
            d["max_tries"] = r.max_tries;
            d["max_curvature"] = r.max_curvature;
            d["kink_min_reach"] = r.kink_min_reach;
            return std::move(d);
          }, PERM_DOC(PermModel, beta_rejection))
      .def("set_beta_rejection", [](ModelHandle& h, pyb::object max_share, float margin, float min_length,
                                    int max_tries, float max_curvature, float kink_min_reach) {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (max_share.is_none()) return h.model->priors().set_beta_rejection(nullptr);
            model::BetaRejection r;
            r.max_share = max_share.cast<float>();
            r.margin = margin;
            r.min_length = min_length;
            r.max_tries = max_tries;
            r.max_curvature = max_curvature;
            r.kink_min_reach = kink_min_reach;
            h.model->priors().set_beta_rejection(&r);
          }, pyb::arg("max_share"), pyb::arg("margin") = 0.002f, pyb::arg("min_length") = 0.01f,
          pyb::arg("max_tries") = 8, pyb::arg("max_curvature") = 0.f, pyb::arg("kink_min_reach") = 0.f,
          PERM_DOC(PermModel, set_beta_rejection))
      .def("hair_artefact_share", [](ModelHandle& h, pyb::handle theta, pyb::handle beta, float margin,
                                     float min_length, float max_curvature, float kink_min_reach) {
            nn::Tensor t = tensor_from(theta, "theta"), b = tensor_from(beta, "beta");
            model::BetaRejection r;
            r.margin = margin;
            r.min_length = min_length;
            r.max_curvature = max_curvature;
            r.kink_min_reach = kink_min_reach;
            pyb::gil_scoped_release rel;
            std::lock_guard<std::mutex> lock(h.mutex);
            return h.model->hair_artefact_share(t, b, r);
          }, pyb::arg("theta"), pyb::arg("beta"), pyb::arg("margin") = 0.002f, pyb::arg("min_length") = 0.01f,
          pyb::arg("max_curvature") = 0.f, pyb::arg("kink_min_reach") = 0.f,
          PERM_DOC(PermModel, hair_artefact_share))
      .def("last_beta_draws", [](ModelHandle& h) {
            std::lock_guard<std::mutex> lock(h.mutex);
            return h.model->last_beta_draws();
          }, PERM_DOC(PermModel, last_beta_draws))
      .def("beta_prior", [](ModelHandle& h) -> pyb::object {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (!h.model->priors().has_beta_prior()) return pyb::none();
            const pyb::ssize_t wd = h.model->config().residual.w_dim, k = h.model->priors().beta_prior_components(),
                               K = h.model->priors().beta_prior_mixture_size();
            const auto& m = h.model->priors().beta_prior_mean();
            const auto& a = h.model->priors().beta_prior_axes();
            // One Gaussian: (wd,), (k, wd); a mixture: (K, wd), (K, k, wd).
            pyb::array_t<float> mean(K == 1 ? std::vector<pyb::ssize_t>{wd} : std::vector<pyb::ssize_t>{K, wd});
            pyb::array_t<float> axes(K == 1 ? std::vector<pyb::ssize_t>{k, wd} : std::vector<pyb::ssize_t>{K, k, wd});
            std::copy(m.begin(), m.end(), mean.mutable_data());
            std::copy(a.begin(), a.end(), axes.mutable_data());
            return pyb::make_tuple(mean, axes);
          }, PERM_DOC(PermModel, beta_prior))
      .def("set_beta_prior", [](ModelHandle& h, pyb::object mean, pyb::object axes, pyb::object weights) {
            std::vector<float> m, a, w;
            auto flat = [](pyb::object o, const char* what, std::vector<float>& out, int ndim_a, int ndim_b) {
              FArray arr = FArray::ensure(o);
              if (!arr) throw std::invalid_argument(std::string("set_beta_prior: ") + what + " must be a float array");
              if (arr.ndim() != ndim_a && arr.ndim() != ndim_b)
                throw std::invalid_argument(std::string("set_beta_prior: ") + what + " has " + std::to_string(arr.ndim()) +
                                            " dimensions");
              out.assign(arr.data(), arr.data() + arr.size());
              return int(arr.ndim());
            };
            if (!mean.is_none()) {
              const int nd = flat(mean, "mean", m, 1, 2);
              if (axes.is_none()) throw std::invalid_argument("set_beta_prior: axes are required with a mean");
              flat(axes, "axes", a, nd + 1, nd + 1);
              if (nd == 2 && weights.is_none())
                throw std::invalid_argument("set_beta_prior: a mixture (mean (K, w_dim)) needs weights (K,)");
              if (nd == 1 && !weights.is_none())
                throw std::invalid_argument("set_beta_prior: weights belong to a mixture, whose mean is (K, w_dim)");
              if (nd == 2) flat(weights, "weights", w, 1, 1);
              else w = {1.f};
              if (nd == 2 && m.size() != w.size() * size_t(h.model->config().residual.w_dim))
                throw std::invalid_argument("set_beta_prior: mean must be (K, w_dim) with K = len(weights)");
            }
            std::lock_guard<std::mutex> lock(h.mutex);
            h.model->priors().set_beta_prior_mixture(w, m, a);
          }, pyb::arg("mean"), pyb::arg("axes") = pyb::none(), pyb::arg("weights") = pyb::none(),
          PERM_DOC(PermModel, set_beta_prior))
      .def("beta_prior_weights", [](ModelHandle& h) -> pyb::object {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (!h.model->priors().has_beta_prior()) return pyb::none();
            const auto& w = h.model->priors().beta_prior_weights();
            pyb::array_t<float> out(std::vector<pyb::ssize_t>{pyb::ssize_t(w.size())});
            std::copy(w.begin(), w.end(), out.mutable_data());
            return std::move(out);
          }, PERM_DOC(PermModel, beta_prior_weights))
      .def("theta_prior", [](ModelHandle& h) -> pyb::object {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (!h.model->priors().has_theta_prior()) return pyb::none();
            const pyb::ssize_t wd = h.model->priors().theta_prior_in_z() ? h.model->config().guide.z_dim : h.model->config().guide.w_dim,
                               k = h.model->priors().theta_prior_components(), nws = h.model->config().theta_ws();
            const bool wplus = h.model->priors().theta_prior_in_wplus();
            const auto& m = h.model->priors().theta_prior_mean();
            const auto& a = h.model->priors().theta_prior_axes();
            pyb::array_t<float> mean(wplus ? std::vector<pyb::ssize_t>{nws, wd} : std::vector<pyb::ssize_t>{wd});
            pyb::array_t<float> axes(wplus ? std::vector<pyb::ssize_t>{k, nws, wd} : std::vector<pyb::ssize_t>{k, wd});
            std::copy(m.begin(), m.end(), mean.mutable_data());
            std::copy(a.begin(), a.end(), axes.mutable_data());
            return pyb::make_tuple(mean, axes);
          }, PERM_DOC(PermModel, theta_prior))
      .def("theta_rejection", [](ModelHandle& h) -> pyb::object {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (!h.model->priors().has_theta_rejection()) return pyb::none();
            const auto& r = h.model->priors().theta_rejection();
            pyb::dict d;
            d["max_share"] = r.max_share;
            d["margin"] = r.margin;
            d["max_tries"] = r.max_tries;
            d["centre_tries"] = r.centre_tries;
            d["shrink"] = r.shrink;
            return std::move(d);
          }, PERM_DOC(PermModel, theta_rejection))
      .def("set_theta_rejection", [](ModelHandle& h, pyb::object max_share, float margin, int max_tries,
                                     int centre_tries, float shrink) {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (max_share.is_none()) return h.model->priors().set_theta_rejection(nullptr);
            model::ThetaRejection r;
            r.max_share = max_share.cast<float>();
            r.margin = margin;
            r.max_tries = max_tries;
            r.centre_tries = centre_tries;
            r.shrink = shrink;
            h.model->priors().set_theta_rejection(&r);
          }, pyb::arg("max_share"), pyb::arg("margin") = 0.002f, pyb::arg("max_tries") = 32,
          pyb::arg("centre_tries") = 1, pyb::arg("shrink") = 1.f,
          PERM_DOC(PermModel, set_theta_rejection))
      .def("guide_penetration_share", [](ModelHandle& h, pyb::handle theta, float margin) {
            nn::Tensor t = tensor_from(theta, "theta");
            pyb::gil_scoped_release rel;
            std::lock_guard<std::mutex> lock(h.mutex);
            return h.model->guide_penetration_share(t, margin);
          }, pyb::arg("theta"), pyb::arg("margin") = 0.002f,
          PERM_DOC(PermModel, guide_penetration_share))
      .def("last_theta_draws", [](ModelHandle& h) {
            std::lock_guard<std::mutex> lock(h.mutex);
            return h.model->last_theta_draws();
          }, PERM_DOC(PermModel, last_theta_draws))
      .def("theta_prior_centres", [](ModelHandle& h) -> pyb::object {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (!h.model->priors().has_theta_prior_centres()) return pyb::none();
            const auto& c = h.model->priors().theta_prior_centres();
            const pyb::ssize_t K = h.model->priors().theta_prior_kernels();
            const bool z = h.model->priors().theta_prior_in_z(), wplus = h.model->priors().theta_prior_in_wplus();
            const pyb::ssize_t wd = z ? h.model->config().guide.z_dim : h.model->config().guide.w_dim;
            pyb::array_t<float> out(wplus ? std::vector<pyb::ssize_t>{K, h.model->config().theta_ws(), wd}
                                          : std::vector<pyb::ssize_t>{K, wd});
            std::copy(c.begin(), c.end(), out.mutable_data());
            return pyb::make_tuple(out, h.model->priors().theta_prior_bandwidth());
          }, PERM_DOC(PermModel, theta_prior_centres))
      .def("beta_centres", [](ModelHandle& h) -> pyb::object {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (!h.model->priors().has_beta_centres()) return pyb::none();
            const auto& c = h.model->priors().beta_centres();
            const pyb::ssize_t wd = h.model->config().residual.w_dim, K = pyb::ssize_t(c.size()) / wd;
            pyb::array_t<float> out(std::vector<pyb::ssize_t>{K, wd});
            std::copy(c.begin(), c.end(), out.mutable_data());
            return pyb::make_tuple(out, h.model->priors().beta_centre_bandwidth());
          }, PERM_DOC(PermModel, beta_centres))
      .def("set_beta_centres", [](ModelHandle& h, pyb::object centres, float bandwidth) {
            std::vector<float> c;
            if (!centres.is_none()) {
              FArray cc = FArray::ensure(centres);
              if (cc.ndim() != 2 || cc.shape(1) != h.model->config().residual.w_dim)
                throw std::invalid_argument("set_beta_centres: centres must be (K, w_dim = " +
                                            std::to_string(h.model->config().residual.w_dim) + ")");
              c.assign(cc.data(), cc.data() + cc.size());
            }
            std::lock_guard<std::mutex> lock(h.mutex);
            h.model->priors().set_beta_centres(c, bandwidth);
          }, pyb::arg("centres"), pyb::arg("bandwidth") = 0.5f, PERM_DOC(PermModel, set_beta_centres))
      .def("theta_prior_space", [](ModelHandle& h) -> pyb::object {
            std::lock_guard<std::mutex> lock(h.mutex);
            if (!h.model->priors().has_theta_prior()) return pyb::none();
            return pyb::str(h.model->priors().theta_prior_in_z() ? "z" : h.model->priors().theta_prior_in_wplus() ? "w+" : "w");
          }, PERM_DOC(PermModel, theta_prior_space))
      .def("set_theta_prior", [](ModelHandle& h, pyb::object mean, pyb::object axes, const std::string& space,
                                 pyb::object centres, float bandwidth) {
            std::vector<float> m, a, c;
            if (!mean.is_none()) {
              FArray mm = FArray::ensure(mean), aa = FArray::ensure(axes);
              if (!mm || !aa) throw std::invalid_argument("set_theta_prior: mean and axes must be float arrays");
              if ((mm.ndim() != 1 && mm.ndim() != 2) || aa.ndim() != mm.ndim() + 1)
                throw std::invalid_argument("set_theta_prior: mean must be (w_dim,) with axes (k, w_dim), or "
                                            "(theta_ws, w_dim) with axes (k, theta_ws, w_dim)");
              for (pyb::ssize_t d = 0; d < mm.ndim(); ++d)
                if (aa.shape(d + 1) != mm.shape(d))
                  throw std::invalid_argument("set_theta_prior: axes must be (k,) + mean.shape");
              if (mm.ndim() == 2 && mm.shape(0) != h.model->config().theta_ws())
                throw std::invalid_argument("set_theta_prior: a W+ mean must be (theta_ws, w_dim) = (" +
                                            std::to_string(h.model->config().theta_ws()) + ", w_dim)");
              m.assign(mm.data(), mm.data() + mm.size());
              a.assign(aa.data(), aa.data() + aa.size());
              if (!centres.is_none()) {
                FArray cc = FArray::ensure(centres);
                if (!cc || cc.ndim() != mm.ndim() + 1)
                  throw std::invalid_argument("set_theta_prior: centres must be a float array (K,) + mean.shape");
                for (pyb::ssize_t d = 0; d < mm.ndim(); ++d)
                  if (cc.shape(d + 1) != mm.shape(d))
                    throw std::invalid_argument("set_theta_prior: centres must be (K,) + mean.shape");
                c.assign(cc.data(), cc.data() + cc.size());
              }
            } else if (!axes.is_none() || !centres.is_none()) {
              throw std::invalid_argument("set_theta_prior: axes or centres without a mean");
            }
            if (space != "w" && space != "z")
              throw std::invalid_argument("set_theta_prior: space must be 'w' (W or W+, by the mean's shape) or 'z'");
            std::lock_guard<std::mutex> lock(h.mutex);
            h.model->priors().set_theta_prior(m, a, space == "z", c, bandwidth);
          }, pyb::arg("mean"), pyb::arg("axes") = pyb::none(), pyb::arg("space") = "w",
          pyb::arg("centres") = pyb::none(), pyb::arg("bandwidth") = 1.f,
          PERM_DOC(PermModel, set_theta_prior))
      .def("sample", [](ModelHandle& h, uint64_t seed, float psi, bool shared) {
            std::pair<nn::Tensor, nn::Tensor> tb;
            {
              pyb::gil_scoped_release rel;
              std::lock_guard<std::mutex> lock(h.mutex);
              tb = h.model->sample(seed, psi, shared);
            }
            return pyb::make_tuple(numpy_from(tb.first), numpy_from(tb.second));
          }, pyb::arg("seed"), pyb::arg("truncation") = 1.f, pyb::arg("shared_draw") = false,
          PERM_DOC(PermModel, sample))
      .def("encode_beta", [](ModelHandle& h, pyb::handle residual, pyb::handle mask) {
            nn::Tensor r = tensor_from(residual, "residual"), mk = tensor_from(mask, "mask");
            const int R = h.model->config().texture_resolution();
            if (r.ndim() == 3) r = r.reshape({1, r.dim(0), r.dim(1), r.dim(2)});
            if (mk.ndim() == 2) mk = mk.reshape({1, 1, mk.dim(0), mk.dim(1)});
            if (mk.ndim() == 3) mk = mk.reshape({1, mk.dim(0), mk.dim(1), mk.dim(2)});
            (void)R;
            nn::Tensor out;
            {
              pyb::gil_scoped_release rel;
              std::lock_guard<std::mutex> lock(h.mutex);
              out = h.model->encode_beta(r, mk);
            }
            return numpy_from(out);
          }, pyb::arg("residual"), pyb::arg("mask"),
          PERM_DOC(PermModel, encode_beta))
      .def("generate", [](ModelHandle& h, pyb::handle theta, pyb::handle beta, pyb::handle roots, bool filter,
                          float min_length, float mask_threshold) {
            const auto t_entry = Clock::now();
            nn::Tensor th = tensor_from(theta, "theta"), be = tensor_from(beta, "beta");
            auto r = as_float_array(roots, "roots", 3);
            model::FilterOptions f;
            f.enabled = filter;
            f.min_length = min_length;
            f.mask_threshold = mask_threshold;
            auto res = std::make_shared<GenerateResult>();
            res->pool = h.pool;
            const size_t n = size_t(r.shape(0));
            {
              pyb::gil_scoped_release rel;
              std::lock_guard<std::mutex> lock(h.mutex);
              // A buffer of an earlier result nobody holds any more: the decode below writes into its pages.
              h.pool->give(h.model->reuse_strands(h.pool->take_strands(n * kStrandSamples * 3)));
              const model::PermOutput& o = h.model->generate(th, be, r.data(), n, f);
              const auto t_out = Clock::now();
              res->strands = h.model->take_strands();  // moved, not copied: this result owns them now
              res->guide_strands = o.guide_strands;
              res->kept = o.kept;
              res->texture = o.texture.clone();
              res->guide_texture = o.guide_texture.clone();
              res->mask = o.mask.clone();
              res->report = o.report;
              res->timings = o.timings_ms;
              res->branches_concurrent = o.branches_concurrent;
              res->timings["output"] = ms_since(t_out);
            }
            res->timings["total"] = ms_since(t_entry);
            return res;
          }, pyb::arg("theta"), pyb::arg("beta"), pyb::arg("roots"), pyb::arg("filter") = true,
          pyb::arg("min_length") = model::FilterOptions{}.min_length,
          pyb::arg("mask_threshold") = model::FilterOptions{}.mask_threshold,
          PERM_DOC(PermModel, generate))
      .def("generate_points", [](ModelHandle& h, pyb::handle theta, pyb::handle beta, pyb::handle roots, int points,
                                 pyb::object out, bool filter, float min_length, float mask_threshold, int coeffs) {
            const auto t_entry = Clock::now();
            nn::Tensor th = tensor_from(theta, "theta"), be = tensor_from(beta, "beta");
            auto r = as_float_array(roots, "roots", 3);
            const size_t n = size_t(r.shape(0));
            if (points < 2 || points > 1000)
              throw pyb::value_error("generate_points: points per strand must be in [2, 1000], got " +
                                     std::to_string(points));
            const size_t want = n * size_t(points) * 3;
            const std::string expect = "(" + std::to_string(n) + ", " + std::to_string(points) + ", 3)";
            pyb::object result;
            float* dst = nullptr;
            if (out.is_none()) {
              // A fresh array for this caller alone, over a pooled buffer (warm pages) that returns to the pool
              // when the array and all its views are dropped.
              auto holder = std::make_unique<PooledArray>();
              holder->pool = h.pool;
              holder->data = h.pool->take_array(want);
              grow_huge(holder->data, want);  // huge pages, advised before the first touch
              holder->data.resize(want);
              dst = holder->data.data();
              PooledArray* raw = holder.release();
              pyb::capsule owner(raw, [](void* p) { delete static_cast<PooledArray*>(p); });
              result = pyb::array_t<float>({pyb::ssize_t(n), pyb::ssize_t(points), pyb::ssize_t(3)}, dst, owner);
            } else {
              // The caller's buffer, written in place: float32, C-contiguous, writeable, (N, points, 3) or
              // (N * points, 3).
              if (!pyb::isinstance<pyb::array>(out))
                throw pyb::value_error("generate_points: out must be a numpy array, got " +
                                       std::string(pyb::str(out.get_type().attr("__name__"))));
              auto a = out.cast<pyb::array>();
              if (!a.dtype().is(pyb::dtype::of<float>()))
                throw pyb::value_error("generate_points: out must have dtype float32, got " +
                                       std::string(pyb::str(a.dtype())));
              std::string shape = "(";
              for (pyb::ssize_t d = 0; d < a.ndim(); ++d) shape += (d ? ", " : "") + std::to_string(a.shape(d));
              shape += a.ndim() == 1 ? ",)" : ")";
              const bool full = a.ndim() == 3 && size_t(a.shape(0)) == n && a.shape(1) == points && a.shape(2) == 3;
              const bool flat = a.ndim() == 2 && size_t(a.shape(0)) == n * size_t(points) && a.shape(1) == 3;
              if (!full && !flat)
                throw pyb::value_error("generate_points: out must have shape " + expect + " (or (" +
                                       std::to_string(n * size_t(points)) + ", 3)) for " + std::to_string(n) +
                                       " roots x " + std::to_string(points) + " points, got " + shape);
              if (!(a.flags() & pyb::array::c_style))
                throw pyb::value_error("generate_points: out must be C-contiguous (got a strided view; use "
                                       "numpy.ascontiguousarray or a fresh numpy.empty)");
              if (!a.writeable()) throw pyb::value_error("generate_points: out is read-only (not writeable)");
              dst = static_cast<float*>(a.mutable_data());
              result = a;
            }
            model::FilterOptions f;
            f.enabled = filter;
            f.min_length = min_length;
            f.mask_threshold = mask_threshold;
            model::FilterReport rep;
            std::map<std::string, double> timings;
            const double ms_buffer = ms_since(t_entry);  // inputs and the output buffer
            {
              pyb::gil_scoped_release rel;
              std::lock_guard<std::mutex> lock(h.mutex);
              // After a generate() took the model's strands, decode into a dropped result's buffer, not fresh pages.
              h.pool->give(h.model->reuse_strands(h.pool->take_strands(n * kStrandSamples * 3)));
              rep = h.model->generate_points(th, be, r.data(), n, points, dst, f, coeffs);
              timings = h.model->last_output().timings_ms;
            }
            const auto t_out = Clock::now();
            pyb::dict d;
            d["roots"] = rep.roots;
            d["kept"] = rep.kept;
            d["bald"] = rep.bald;
            d["short"] = rep.short_strands;
            timings["output"] = ms_buffer + ms_since(t_out);
            timings["total"] = ms_since(t_entry);
            return pyb::make_tuple(result, d, timings);
          }, pyb::arg("theta"), pyb::arg("beta"), pyb::arg("roots"), pyb::arg("points"), pyb::arg("out") = pyb::none(),
          pyb::arg("filter") = true, pyb::arg("min_length") = model::FilterOptions{}.min_length,
          pyb::arg("mask_threshold") = model::FilterOptions{}.mask_threshold, pyb::arg("coeffs") = kMaxCoeffs,
          PERM_DOC(PermModel, generate_points))
      .def("guide_strands", [](ModelHandle& h) {
            Strands g;
            {
              pyb::gil_scoped_release rel;  // a call in flight may hold the model (and want the GIL back)
              std::lock_guard<std::mutex> lock(h.mutex);
              g = h.model->last_output().guide_strands;
            }
            return g;
          }, PERM_DOC(PermModel, guide_strands))
      .def("release_buffers", [](ModelHandle& h) { h.pool->clear(); },
           PERM_DOC(PermModel, release_buffers))
      .def("backward", [](ModelHandle& h, pyb::handle grad_points, pyb::handle grad_texture) {
            auto g = FArray::ensure(grad_points);
            if (!g) throw pyb::type_error("grad_points: expected an array of numbers");
            nn::Tensor gt;
            if (!grad_texture.is_none()) {
              gt = tensor_from(grad_texture, "grad_texture");
              if (gt.ndim() == 3) gt = gt.reshape({1, gt.dim(0), gt.dim(1), gt.dim(2)});
            }
            const size_t want = h.model->last_output().kept.size() * kStrandSamples * 3;
            if (size_t(g.size()) != want)
              throw pyb::value_error("grad_points: expected " + std::to_string(want / 3) +
                                     " x 3 values (the last output's kept strands x 100 points), got " +
                                     std::to_string(g.size()));
            std::pair<nn::Tensor, nn::Tensor> out;
            {
              pyb::gil_scoped_release rel;
              std::lock_guard<std::mutex> lock(h.mutex);
              out = h.model->backward(g.data(), gt);
            }
            return pyb::make_tuple(numpy_from(out.first), numpy_from(out.second));
          }, pyb::arg("grad_points"), pyb::arg("grad_texture") = pyb::none(),
          PERM_DOC(PermModel, backward))
      .def("fit3d", [](ModelHandle& h, const Strands& target, int warmup, int steps, float lr, float noise,
                       float texture_weight, size_t roots_per_step, bool encoder_init, bool prior_init,
                       float centre_lr, uint64_t seed, pyb::object progress) {
            fit::Fit3DOptions o;
            o.warmup_steps = warmup;
            o.steps = steps;
            o.learning_rate = lr;
            o.noise = noise;
            o.texture_weight = texture_weight;
            o.roots_per_step = roots_per_step;
            o.init_beta_from_encoder = encoder_init;
            o.init_theta_from_prior = prior_init;
            o.centre_learning_rate = centre_lr;
            o.seed = seed;
            fit::Fit3DCallback cb;
            if (!progress.is_none())
              cb = [&progress](int step, int total, double loss) {
                pyb::gil_scoped_acquire gil;
                pyb::object r = progress(step, total, loss);
                return r.is_none() || r.cast<bool>();  // return False to cancel
              };
            pyb::gil_scoped_release rel;
            std::lock_guard<std::mutex> lock(h.mutex);
            return fit::fit_3d(*h.model, *h.head, target, o, cb);
          }, pyb::arg("target"), pyb::arg("warmup_steps") = fit::Fit3DOptions{}.warmup_steps,
          pyb::arg("steps") = fit::Fit3DOptions{}.steps, pyb::arg("learning_rate") = fit::Fit3DOptions{}.learning_rate,
          pyb::arg("noise") = fit::Fit3DOptions{}.noise, pyb::arg("texture_weight") = fit::Fit3DOptions{}.texture_weight,
          pyb::arg("roots_per_step") = fit::Fit3DOptions{}.roots_per_step, pyb::arg("init_beta_from_encoder") = true,
          pyb::arg("init_theta_from_prior") = false,
          pyb::arg("centre_learning_rate") = fit::Fit3DOptions{}.centre_learning_rate,
          pyb::arg("seed") = fit::Fit3DOptions{}.seed, pyb::arg("progress") = pyb::none(),
          PERM_DOC(PermModel, fit3d))
      .def("fit_image", [](ModelHandle& h, pyb::handle roots, const fit::Camera& camera, pyb::handle image,
                           pyb::object mask, bool sdf, bool occlude, bool push_out, bool from_prior,
                           float centre_lr, int warmup, int steps, float lr, float wd,
                           float orientation_w, float mask_bce_w, float penetration_w, float radius_px,
                           float opacity, pyb::object theta0, pyb::object beta0, pyb::object progress) {
            // Everything is read and checked here, before the long work (make_target: camera of the
            // image's size, head in view, mask of the image's size, not empty, not the whole image).
            auto r = as_float_array(roots, "roots", 3);
            if (r.shape(0) < 1) throw pyb::value_error("roots: expected (N, 3) with N >= 1");
            std::vector<float> rv(r.data(), r.data() + r.size());
            for (float v : rv)
              if (!std::isfinite(v)) throw pyb::value_error("roots: expected finite values (metres, our frame)");
            const Image img = image_from_numpy(image, "image");
            Image mk;
            if (!mask.is_none()) mk = image_from_numpy(mask, "mask");
            nn::Tensor th, be;
            if (!theta0.is_none()) th = tensor_from(theta0, "theta0");
            if (!beta0.is_none()) be = tensor_from(beta0, "beta0");
            fit::LatentImageFitOptions o;
            o.warmup_steps = warmup;
            o.steps = steps;
            o.learning_rate = lr;
            o.weight_decay = wd;
            o.raster.radius_px = radius_px;
            o.raster.opacity = opacity;
            o.weights.orientation = orientation_w;
            o.weights.mask_bce = mask_bce_w;
            o.weights.penetration = sdf ? penetration_w : 0.0f;  // sdf=False: no penetration term
            o.push_out = push_out;
            o.init_theta_from_prior = from_prior;
            o.centre_learning_rate = centre_lr;
            std::function<bool(int, int, const fit::ImageLossTerms&)> cb;
            if (!progress.is_none())
              cb = [&progress](int step, int total, const fit::ImageLossTerms& t) {
                pyb::gil_scoped_acquire gil;
                pyb::object ret = progress(step, total, terms_dict(t));
                return ret.is_none() || ret.cast<bool>();  // return False to stop (cancel)
              };
            fit::LatentImageFitResult res;
            {
              pyb::gil_scoped_release rel;
              std::lock_guard<std::mutex> lock(h.mutex);
              const auto& v = h.head->mesh().vertices;
              float lo[3] = {v[0], v[1], v[2]}, hi[3] = {v[0], v[1], v[2]};
              for (size_t i = 0; i < v.size(); i += 3)
                for (int k = 0; k < 3; ++k) { lo[k] = std::min(lo[k], v[i + k]); hi[k] = std::max(hi[k], v[i + k]); }
              fit::OrientationOptions oo;
              const fit::ImageTarget target = fit::make_target(img, mask.is_none() ? nullptr : &mk, camera, lo, hi,
                                                               orientation_w > 0 ? &oo : nullptr, "image", "mask");
              std::vector<float> occ;
              if (occlude) {  // the face hides hair behind it, as in the photograph
                occ = fit::occluder_depth(h.head->bvh(), camera);
                o.raster.occluder = &occ;
              }
              res = fit::fit_image_latents(*h.model, rv, camera, target,
                                           sdf || push_out ? &h.head->sdf_grid() : nullptr, o, th, be, cb);
            }
            pyb::dict d;
            d["theta"] = numpy_from(res.theta);
            d["beta"] = numpy_from(res.beta);
            d["points"] = pyb::array_t<float>(std::vector<pyb::ssize_t>{pyb::ssize_t(res.strands.num_points()), 3},
                                              res.strands.points.data());
            d["offsets"] = pyb::array_t<int32_t>(pyb::ssize_t(res.strands.offsets.size()), res.strands.offsets.data());
            d["strands"] = std::move(res.strands);
            d["best"] = terms_dict(res.best);
            d["initial"] = terms_dict(res.initial);
            pyb::list hist;
            for (const auto& t : res.history) hist.append(terms_dict(t));
            d["history"] = hist;
            d["best_step"] = res.best_step;
            d["started_at_centre"] = res.started_at_centre;
            d["cancelled"] = res.cancelled;
            d["seconds"] = res.seconds;
            return d;
          }, pyb::arg("roots"), pyb::arg("camera"), pyb::arg("image"), pyb::arg("mask") = pyb::none(),
          pyb::arg("sdf") = true, pyb::arg("occlude") = true, pyb::arg("push_out") = false,
          pyb::arg("init_theta_from_prior") = false,
          pyb::arg("centre_learning_rate") = fit::LatentImageFitOptions{}.centre_learning_rate,
          pyb::arg("warmup_steps") = fit::LatentImageFitOptions{}.warmup_steps,
          pyb::arg("steps") = fit::LatentImageFitOptions{}.steps,
          pyb::arg("learning_rate") = fit::LatentImageFitOptions{}.learning_rate,
          pyb::arg("weight_decay") = fit::LatentImageFitOptions{}.weight_decay,
          pyb::arg("orientation_weight") = fit::ImageLossWeights{}.orientation,
          pyb::arg("mask_bce_weight") = fit::ImageLossWeights{}.mask_bce,
          pyb::arg("penetration_weight") = fit::ImageLossWeights{}.penetration,
          pyb::arg("radius_px") = fit::RasterOptions{}.radius_px, pyb::arg("opacity") = fit::RasterOptions{}.opacity,
          pyb::arg("theta0") = pyb::none(), pyb::arg("beta0") = pyb::none(), pyb::arg("progress") = pyb::none(),
          PERM_DOC(PermModel, fit_image));

  pyb::class_<fit::Fit3DResult>(m, "Fit3DResult", PERM_DOC(fit, Fit3DResult))
      .def_property_readonly("theta", [](const fit::Fit3DResult& r) { return numpy_from(r.theta); })
      .def_property_readonly("beta", [](const fit::Fit3DResult& r) { return numpy_from(r.beta); })
      .def_readonly("best_step", &fit::Fit3DResult::best_step)
      .def_readonly("started_at_centre", &fit::Fit3DResult::started_at_centre)
      .def_readonly("best_loss", &fit::Fit3DResult::best_loss)
      .def_readonly("position_error", &fit::Fit3DResult::position_error)
      .def_readonly("curvature_error", &fit::Fit3DResult::curvature_error)
      .def_readonly("initial_position_error", &fit::Fit3DResult::initial_position_error)
      .def_readonly("initial_curvature_error", &fit::Fit3DResult::initial_curvature_error)
      .def_readonly("seconds", &fit::Fit3DResult::seconds)
      .def_readonly("cancelled", &fit::Fit3DResult::cancelled);

  m.def("legacy_randn", [](uint32_t seed, size_t n) {
    auto v = model::legacy_randn(seed, n);
    return to_numpy(std::move(v), {pyb::ssize_t(n)});
  }, pyb::arg("seed"), pyb::arg("n"), PERM_DOC(model, legacy_randn));
}

}  // namespace perm::py
