"""Perm Hair for Blender: Perm parametric hair (He et al., ICLR 2025) as Curves on our head.

Layout: ``core/`` is bpy-free (native-module guard, models and slider directions, parameters, engine,
edits); the bpy layer is ``curves`` (the Curves writer), ``scene`` (our head, root uvs), ``hair`` (hair
objects and their stored latents), ``props``/``live`` (panel properties, debounced timers), ``ops``,
``ui`` and ``api`` (headless Python API); ``batch`` is the batch script. Relative imports only, so the same
package installs as a legacy add-on (``bl_info``, 3.4-4.1) and as an extension (``blender_manifest.toml``,
4.2+). A missing or incompatible native module never raises here: the preferences and the panel say why.
"""
bl_info = {
    "name": "Perm Hair",
    "author": "Perm Hair authors",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "View3D > Add > Perm Hair; View3D > Sidebar > Perm",
    "description": "Parametric hair (Perm) on a scalp: haircut and curl sliders, edits, export, batch",
    "category": "Add Curve",
}

_registered = []


def register():
    import bpy
    from . import api, ops, props, ui
    from .core import native

    native.load()  # never raises; native.status() says why when it failed
    props.register()
    for cls in ui.CLASSES + ops.CLASSES:
        bpy.utils.register_class(cls)
        _registered.append(cls)
    add_menu = getattr(bpy.types, "VIEW3D_MT_add", None)
    if add_menu is not None:
        add_menu.append(ui.menu_add)
    bpy.types.TOPBAR_MT_file_export.append(ui.menu_export)
    bpy.types.TOPBAR_MT_file_import.append(ui.menu_import)
    api.register_handlers()
    from . import fit_ops
    fit_ops.register()
    try:  # the preference path, when set earlier
        prefs = bpy.context.preferences.addons[ui.ADDON_ID].preferences
        if prefs.native_path:
            native.set_extra_path(bpy.path.abspath(prefs.native_path))
            native.load(force=True)
    except (KeyError, AttributeError):
        pass


def unregister():
    import bpy
    from . import api, props, ui

    api.unregister_handlers()
    from . import fit_ops
    fit_ops.unregister()
    bpy.types.TOPBAR_MT_file_export.remove(ui.menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(ui.menu_import)
    add_menu = getattr(bpy.types, "VIEW3D_MT_add", None)
    if add_menu is not None:
        add_menu.remove(ui.menu_add)
    while _registered:
        bpy.utils.unregister_class(_registered.pop())
    props.unregister()
