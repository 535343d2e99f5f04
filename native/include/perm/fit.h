// The image side of fitting (perm::fit): camera, orientation maps, soft strand rasteriser, image losses,
// condition renders and the point-fitting loop. See docs/FIT.md.
#pragma once

#include "perm/fit/camera.h"
#include "perm/fit/conditions.h"
#include "perm/fit/image_fit.h"
#include "perm/fit/losses.h"
#include "perm/fit/orientation.h"
#include "perm/fit/raster.h"
