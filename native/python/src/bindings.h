// Shared helpers for the bindings. Arrays cross as numpy float32 C-contiguous without copies where the
// C++ side owns the memory (the array keeps its owner alive through its base object).
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <stdexcept>
#include <string>
#include <vector>

#include "docstrings.inl"  // PERM_DOC: the docstrings, generated from the headers' doc comments
#include "perm/strands.h"

namespace perm {
class MeshBVH;
}

namespace perm::py {
namespace pyb = pybind11;

void bind_hair(pyb::module_& m);
void bind_io(pyb::module_& m);
void bind_codec(pyb::module_& m);
void bind_scalp(pyb::module_& m);
void bind_groom(pyb::module_& m);
void bind_fit(pyb::module_& m);
void bind_train(pyb::module_& m);
void bind_model(pyb::module_& m);
void bind_trainers(pyb::module_& m);
void bind_eval(pyb::module_& m);
void bind_register(pyb::module_& m);

// A numpy view of `data` (shape `shape`) that keeps `owner` alive. No copy.
template <typename T>
pyb::array_t<T> view(T* data, std::vector<pyb::ssize_t> shape, pyb::handle owner) {
  return pyb::array_t<T>(shape, data, owner);
}

// Move a std::vector into a numpy array without copying its elements (the vector lives in a capsule).
template <typename T>
pyb::array_t<T> to_numpy(std::vector<T>&& v, std::vector<pyb::ssize_t> shape) {
  auto* heap = new std::vector<T>(std::move(v));
  pyb::capsule owner(heap, [](void* p) { delete static_cast<std::vector<T>*>(p); });
  return pyb::array_t<T>(shape, heap->data(), owner);
}

// A float32 C-contiguous array with the given trailing dimension (-1 = any), or a clear TypeError.
inline pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast> as_float_array(
    pyb::handle obj, const char* name, int trailing = -1) {
  auto a = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>::ensure(obj);
  if (!a) throw pyb::type_error(std::string(name) + ": expected an array of numbers");
  if (trailing >= 0 && (a.ndim() != 2 || a.shape(1) != trailing))
    throw pyb::value_error(std::string(name) + ": expected shape (N, " + std::to_string(trailing) + "), got ndim " +
                           std::to_string(a.ndim()));
  return a;
}

// A named result: an instance of perm.<type_name>, a collections.namedtuple with `fields` (space-separated),
// so `r.positions` reads as well as `positions, normals = r`. The type is made once per name (with the GIL held).
pyb::object named(const char* type_name, const char* fields, pyb::tuple values);
template <typename... Args>
pyb::object named(const char* type_name, const char* fields, Args&&... values) {
  return named(type_name, fields, pyb::make_tuple(std::forward<Args>(values)...));
}

// ClosestPoints(points (N, 3), distances (N,), faces (N,) int32) of points (N, 3) on a mesh; releases the GIL.
pyb::object closest_points(const MeshBVH& bvh, pyb::handle points);

}  // namespace perm::py
