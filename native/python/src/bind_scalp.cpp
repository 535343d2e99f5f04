// Placeholder until the scalp area lands its bindings.
#include "bindings.h"
namespace perm::py {
void bind_scalp(pyb::module_&) {}
}  // namespace perm::py
