// Placeholder until the codec area lands its bindings.
#include "bindings.h"
namespace perm::py {
void bind_codec(pyb::module_&) {}
}  // namespace perm::py
