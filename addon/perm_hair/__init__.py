"""Perm Hair for Blender.

So far this package holds the bpy layer's Curves writer (``curves``), used by the render scripts and
the headless-Blender tests. The add-on proper (registration, panel, operators) is still to be built.
"""
