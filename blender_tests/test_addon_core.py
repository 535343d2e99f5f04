"""What of the add-on's core needs Blender (the bpy-free rest is tested in plain Python: addon/tests)."""


def test_preferences_name_the_kernel_set_this_cpu_runs(addon):
    import perm
    from perm_hair import ui
    line = ui.system_line(perm)
    info = perm.system_info()
    assert line.startswith("Kernels: %s (" % info["kernel_isa"]) and "portable build" in line, line
    assert info["kernel_isa"] in info["kernel_isas"]
    # The wait policy libgomp runs with is said: spinning asks for OMP_WAIT_POLICY=PASSIVE at Blender's start.
    if info["omp_spin_count"] == 0:
        assert line.endswith(", passive waits"), line
    elif info["omp_spin_count"] > 0:
        assert "OMP_WAIT_POLICY=PASSIVE" in line, line
