// The pybind11 module `perm._perm`. Each area binds itself in bind_<area>.cpp.
#include "bindings.h"

#include <map>
#include <string>
#include "perm/file.h"
#include "perm/system.h"

namespace perm::py {

pyb::object named(const char* type_name, const char* fields, pyb::tuple values) {
  // One namedtuple type per name, kept for the life of the interpreter (types are never freed anyway).
  static std::map<std::string, pyb::object>* types = new std::map<std::string, pyb::object>();
  auto it = types->find(type_name);
  if (it == types->end()) {
    pyb::object t = pyb::module_::import("collections").attr("namedtuple")(type_name, fields);
    t.attr("__module__") = "perm";
    it = types->emplace(type_name, t).first;
  }
  return it->second(*values);
}

}  // namespace perm::py

PYBIND11_MODULE(_perm, m) {
  m.doc() = "Native core of Perm Hair: strands, hair files, freq-PCA codec, head and scalp, groom engine.";
  m.attr("__version__") = PERM_VERSION;
  perm::py::bind_hair(m);
  perm::py::bind_io(m);
  perm::py::bind_codec(m);
  perm::py::bind_scalp(m);
  perm::py::bind_groom(m);
  perm::py::bind_fit(m);
  perm::py::bind_train(m);
  perm::py::bind_model(m);
  perm::py::bind_trainers(m);
  perm::py::bind_eval(m);
  perm::py::bind_register(m);

  m.def(
      "system_info",
      [] {
        const perm::SystemInfo s = perm::system_info();
        pybind11::dict d;
        d["kernel_isa"] = s.kernel_isa;
        d["kernel_isas"] = s.kernel_isas;
        d["build_arch"] = s.build_arch;
        d["compiler"] = s.compiler;
        d["cpu_vendor"] = s.cpu_vendor;
        d["cpu_features"] = s.cpu_features;
        d["max_threads"] = s.max_threads;
        d["usable_cpus"] = s.usable_cpus;
        d["omp_spin_count"] = s.omp_spin_count;
        d["text"] = perm::describe_system(s);
        return d;
      },
      PERM_DOC(perm, system_info));
  m.def(
      "write_file_atomic",
      [](const std::string& path, const pybind11::bytes& data) {
        char* ptr = nullptr;
        Py_ssize_t size = 0;
        if (PyBytes_AsStringAndSize(data.ptr(), &ptr, &size) != 0) throw pybind11::error_already_set();
        pybind11::gil_scoped_release release;  // the bytes object stays alive: `data` holds a reference
        perm::write_file_atomic(path, ptr, size_t(size));
      },
      pybind11::arg("path"), pybind11::arg("data"),
      PERM_DOC(perm, write_file_atomic));
  m.def(
      "write_text_atomic",
      [](const std::string& path, const std::string& text) {
        pybind11::gil_scoped_release release;
        perm::write_file_atomic(path, text);
      },
      pybind11::arg("path"), pybind11::arg("text"), PERM_DOC(perm, write_text_atomic));
  m.def("set_kernel_isa", &perm::set_kernel_isa, pybind11::arg("isa"),
        PERM_DOC(perm, set_kernel_isa));
}
