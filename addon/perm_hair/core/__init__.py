"""The add-on's bpy-free core: the native-module guard, models and slider directions, parameters,
the engine (parameters -> fixed-topology point arrays, caches, debouncing) and edits. No bpy import here,
so the core runs (and is tested) in any Python that has numpy and perm."""
