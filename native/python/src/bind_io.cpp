// Placeholder until the io area lands its bindings.
#include "bindings.h"
namespace perm::py {
void bind_io(pyb::module_&) {}
}  // namespace perm::py
