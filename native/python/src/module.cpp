// The pybind11 module `perm._perm`. Each area binds itself in bind_<area>.cpp.
#include "bindings.h"

#include <cstring>
#include <map>
#include <stdexcept>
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

namespace {

// Raise `type` with `what` as its message, decoded as UTF-8 with bad bytes written as \xNN.
void set_error(PyObject* type, const char* what) {
  PyObject* msg = PyUnicode_DecodeUTF8(what, Py_ssize_t(std::strlen(what)), "backslashreplace");
  if (!msg) {
    PyErr_Clear();
    PyErr_SetString(type, "(error message could not be decoded)");
    return;
  }
  PyErr_SetObject(type, msg);
  Py_DECREF(msg);
}

// pybind11's default translation sets the message with PyErr_SetString, which leaves the Python exception
// without any message (a bare ValueError()) when what() is not valid UTF-8, and readers' messages quote bytes of
// the file they refuse (a parser's "last read: '...'", a bad token). Same exception types as pybind11's
// defaults for the standard exceptions; everything else is left to them.
void translate_standard_exceptions(std::exception_ptr p) {
  try {
    if (p) std::rethrow_exception(p);
  } catch (const pyb::builtin_exception&) {  // pybind11's own (value_error, ...): already Python exceptions
    throw;
  } catch (const pyb::error_already_set&) {
    throw;
  } catch (const std::invalid_argument& e) {
    set_error(PyExc_ValueError, e.what());
  } catch (const std::domain_error& e) {
    set_error(PyExc_ValueError, e.what());
  } catch (const std::length_error& e) {
    set_error(PyExc_ValueError, e.what());
  } catch (const std::out_of_range& e) {
    set_error(PyExc_IndexError, e.what());
  } catch (const std::range_error& e) {
    set_error(PyExc_ValueError, e.what());
  } catch (const std::overflow_error& e) {
    set_error(PyExc_OverflowError, e.what());
  } catch (const std::runtime_error& e) {
    set_error(PyExc_RuntimeError, e.what());
  }
}

}  // namespace

}  // namespace perm::py

PYBIND11_MODULE(_perm, m) {
  m.doc() = "Native core of Perm Hair: strands, hair files, freq-PCA codec, head and scalp, groom engine.";
  m.attr("__version__") = PERM_VERSION;
  pybind11::register_exception_translator(perm::py::translate_standard_exceptions);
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
        d["bf16"] = s.bf16;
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
