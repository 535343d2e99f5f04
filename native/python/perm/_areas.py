"""Which native names belong to which area (the C++ library's areas, native/src/<area>): the submodules
perm.hair, perm.io, perm.codec, perm.scalp, perm.groom, perm.fit and perm.train re-export them under these
names, which drop the area's prefix where the native name has one (perm.groom.families is
perm._perm.groom_families). The top level of perm holds only the few names its docstring lists.

AREAS[area] = {public name in perm.<area>: name in perm._perm}. A test checks that every public name of
perm._perm is in exactly one area, so a new binding must be placed here.
"""
AREAS = {
    "hair": {
        "Strands": "Strands", "SanitizeReport": "SanitizeReport", "StrandStats": "StrandStats",
        "sanitize": "sanitize", "resample": "resample", "lengths": "strand_lengths", "stats": "strand_stats",
        "features": "strand_features", "position_error": "position_error", "curvature_error": "curvature_error",
        "mirror": "mirror_strands", "geo_loss": "geo_loss", "STRAND_SAMPLES": "STRAND_SAMPLES",
    },
    "io": {
        "read_hair": "read_hair", "parse_hair": "parse_hair", "read_hair_info": "read_hair_info",
        "write_hair": "write_hair", "encode_hair": "encode_hair", "HairAttributes": "HairAttributes",
        "read_roots": "read_roots", "write_roots": "write_roots", "list_hair_files": "list_hair_files",
        "read_safetensors": "read_safetensors", "write_safetensors": "write_safetensors",
        "read_texture": "read_texture", "write_texture": "write_texture",
        "convert_frame": "convert_frame", "frame_transform": "frame_transform",
        "write_file_atomic": "write_file_atomic", "write_text_atomic": "write_text_atomic",
    },
    "codec": {
        "StrandCodec": "StrandCodec", "MAX_COEFFS": "MAX_COEFFS", "GUIDE_COEFFS": "GUIDE_COEFFS",
        "RESIDUAL_BEGIN": "RESIDUAL_BEGIN",
    },
    "scalp": {
        "Head": "Head", "UserHead": "UserHead", "body_proxy_mesh": "body_proxy_mesh",
        "cartesian_to_spherical": "cartesian_to_spherical", "spherical_to_cartesian": "spherical_to_cartesian",
        "rescale_uv": "rescale_uv", "unrescale_uv": "unrescale_uv", "uv_to_texel": "uv_to_texel",
        "texel_to_uv": "texel_to_uv", "OFFICIAL_SCALP_BOUNDS": "OFFICIAL_SCALP_BOUNDS",
    },
    "groom": {
        "GroomEnvironment": "GroomEnvironment", "families": "groom_families", "sample_style": "groom_sample_style",
        "validate_style": "groom_validate_style", "with_curl_type": "groom_with_curl_type",
        "with_other_curls": "groom_with_other_curls", "with_other_haircut": "groom_with_other_haircut",
        "pair": "groom_pair", "training_seed": "training_seed", "held_out_seed": "held_out_seed",
        "is_held_out_seed": "is_held_out_seed", "HELD_OUT_SEED_BASE": "HELD_OUT_SEED_BASE",
    },
    "fit": {
        "Camera": "Camera", "Fit3DResult": "Fit3DResult", "fit_points": "fit_points", "rasterize": "rasterize",
        "rasterize_backward": "rasterize_backward", "mask_iou_loss": "mask_iou_loss",
        "mask_bce_loss": "mask_bce_loss", "orientation_loss": "orientation_loss",
        "orientation_map": "orientation_map", "orientation_image": "orientation_image",
        "occluder_depth": "occluder_depth", "render_conditions": "render_conditions",
    },
    "train": {
        "TextureDataset": "TextureDataset", "build_texture_pool": "build_texture_pool",
        "check_training_codec": "check_training_codec", "checkpoint_path": "checkpoint_path",
        "latest_checkpoint": "latest_checkpoint", "read_checkpoint": "read_checkpoint",
        "write_checkpoint": "write_checkpoint", "fit_hair_folder": "fit_hair_folder", "fit_texture": "fit_texture",
        "mirror_texture": "mirror_texture", "list_texture_files": "list_texture_files",
        "load_training_strands": "load_training_strands", "train_all": "train_all", "train_codec": "train_codec",
        "texture_contact_sheet": "texture_contact_sheet", "legacy_randn": "legacy_randn",
        "eval_model": "eval_model", "eval_codec": "eval_codec",
    },
}

# Names of perm._perm that are no area's: the model (perm.Model wraps PermModel; PermOutput is its result)
# and the build / CPU queries, all at the top level of perm (PermModel only as perm._perm.PermModel).
TOP_LEVEL = {"PermModel", "PermOutput", "system_info", "set_kernel_isa"}


def export(area, namespace):
    """Fill a submodule's namespace with its area's names (called by perm/<area>.py)."""
    from . import _perm
    names = AREAS[area]
    for public, native in names.items():
        namespace[public] = getattr(_perm, native)
    namespace["__all__"] = sorted(names)
