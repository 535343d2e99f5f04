"""Add Perm Hair on any selected mesh: our head registered onto it, the hair attached to it and on its skin."""
import json
import os

import bpy
import numpy as np
import pytest

ROOTS = 1500
POINTS = 12


def _mesh_object(name, vertices, faces):
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(vertices, np.float64).tolist(), [], np.asarray(faces, np.int64).tolist())
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _our_head_arrays():
    import perm
    h = perm.default_head()
    return np.asarray(h.vertices, np.float64).reshape(-1, 3), np.asarray(h.faces, np.int64).reshape(-1, 3)


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    from perm_hair.core import heads
    heads._heads.clear()
    yield tmp_path / "cache"
    heads._heads.clear()


def _select_only(obj):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def test_add_perm_hair_on_a_scaled_turned_head_attaches_to_it_and_sits_on_its_skin(addon, cache):
    from perm_hair import curves, scene
    V, F = _our_head_arrays()
    a = np.radians(25.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    user = _mesh_object("Customer", (V * [1.1, 1.0, 0.95]) @ R.T * 1.15 + [0.3, 0.0, 0.2], F)
    _select_only(user)
    assert bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS) == {"FINISHED"}
    hair = bpy.context.view_layer.objects.active
    assert hair.type == "CURVES" and hair.data.surface == user and hair.parent == user
    assert scene.UV_MAP in user.data.uv_layers and user.get("perm_head_key")
    assert len([o for o in bpy.data.objects if o.type == "MESH"]) == 1, "our head must not be imported"
    pts = curves.get_positions(hair).reshape(ROOTS, POINTS, 3)
    # Roots on the user's mesh, hair outside it, in its object space (Blender's own BVH of the mesh).
    from mathutils.bvhtree import BVHTree
    co = np.array([v.co[:] for v in user.data.vertices])
    bvh = BVHTree.FromPolygons(co.tolist(), [list(p.vertices) for p in user.data.polygons], all_triangles=True)
    root_dist = np.array([bvh.find_nearest(p.tolist())[3] for p in pts[:, 0]])
    assert root_dist.max() < 1e-3 * 1.15, "roots off the user's mesh by %.3g" % root_dist.max()
    inside = 0
    for p in pts[:, 1:].reshape(-1, 3)[::7]:
        loc, normal, _, dist = bvh.find_nearest(p.tolist())
        if dist > 1e-4 and np.dot(np.asarray(p) - np.asarray(loc), np.asarray(normal)) < -2e-3:
            inside += 1
    assert inside <= 0.005 * len(pts[:, 1:].reshape(-1, 3)[::7]), "%d hair points inside the head" % inside
    # The registration is cached: a second hair on the same mesh does not fit it again.
    from perm_hair.core import heads
    heads._heads.clear()
    assert os.path.isdir(os.path.join(str(cache), "perm_hair", "heads", user["perm_head_key"]))
    _select_only(user)
    assert bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS) == {"FINISHED"}
    # A slider on a user head moves the hair and keeps the roots where they are.
    from perm_hair import api
    hair2 = bpy.context.view_layer.objects.active
    before = curves.get_positions(hair2).reshape(ROOTS, POINTS, 3).copy()
    api.set_params(hair2, beta_sliders=[1.5])
    after = curves.get_positions(hair2).reshape(ROOTS, POINTS, 3)
    assert np.abs(after - before).max() > 1e-4
    np.testing.assert_allclose(after[:, 0], before[:, 0], atol=1e-6)


def test_a_scalp_vertex_group_says_where_hair_grows(addon, cache):
    from perm_hair import curves
    V, F = _our_head_arrays()
    user = _mesh_object("Painted", V * 1.05, F)
    group = user.vertex_groups.new(name="Scalp")
    top = [i for i, v in enumerate(V) if v[2] > 0.09]  # a crown patch only
    group.add(top, 1.0, "REPLACE")
    _select_only(user)
    assert bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS) == {"FINISHED"}
    hair = bpy.context.view_layer.objects.active
    roots = curves.get_positions(hair).reshape(ROOTS, POINTS, 3)[:, 0]
    assert roots[:, 2].min() > 0.09 * 1.05 - 0.01, "roots outside the painted Scalp group"


def test_a_mesh_that_is_no_head_is_refused_with_a_report(addon, cache):
    bpy.ops.mesh.primitive_cube_add(size=0.2)
    cube = bpy.context.view_layer.objects.active
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.subdivide(number_cuts=8)
    bpy.ops.object.mode_set(mode="OBJECT")
    _select_only(cube)
    with pytest.raises(RuntimeError, match="does not look like a head"):
        bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS)
    assert not [o for o in bpy.data.objects if o.type == "CURVES"], "a failed add must leave no hair behind"


def test_fit_to_curves_on_a_user_head_fits_there_and_grows_on_that_head(addon, cache, tmp_path):
    """A groom attached to a user's head (its Surface) is pulled onto ours, fitted, and the new hair grows on
    the user's head from the groom's own roots."""
    import perm
    from perm_hair import api, curves, hair
    tiny = str(tmp_path / "tiny.safetensors")
    perm.Model.random("tiny", seed=3).save(tiny)
    V, F = _our_head_arrays()
    a = np.radians(-30.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    user = _mesh_object("Client", (V * [1.05, 0.95, 1.0]) @ R.T * 1.2 + [0.0, 0.4, 0.1], F)
    n = 15000  # the tiny random model leaves ~10% of its roots bald; a fit keeps its target's roots from 1000 on
    src = api.generate(seed_theta=5, seed_beta=4, roots=n, points=POINTS, model_path=tiny, truncation=1.0,
                       theta_sliders=[2.0, -2.0], surface=user)
    assert src.data.surface == user
    groom = hair.bake(src)
    groom_pts = curves.get_positions(groom).reshape(n, POINTS, 3)
    length = np.linalg.norm(np.diff(groom_pts, axis=1), axis=2).sum(1) / 1.2  # metres of our head
    groom_roots = groom_pts[:, 0].copy()
    assert (length > 0.003).sum() >= 1000
    _select_only(groom)
    before = set(bpy.data.objects)
    assert bpy.ops.perm.fit_curves(synchronous=True, model_path=tiny, warmup_steps=5, steps=15,
                                   roots_per_step=500, points=POINTS) == {"FINISHED"}
    new = [o for o in bpy.data.objects if o not in before]
    assert len(new) == 1 and hair.is_perm_hair(new[0])
    fit = new[0]
    assert fit.data.surface == user, "the fitted hair must grow on the groom's head"
    assert not [o for o in bpy.data.objects if o.get("perm_head")], "our head must not be imported"
    info = json.loads(fit["perm_fit"])
    # Used: the strands not bald (fit targets are 2 mm long or more; lengths change a little through the field).
    # (a root on the scalp's border may map onto a face just off our scalp: such strands are left out)
    assert info["strands"] == n and info["off_scalp"] <= 0.002 * n, info
    assert (length > 0.003).sum() - info["off_scalp"] <= info["used"] <= (length > 0.001).sum(), info
    assert info["head"] == "Client" and info["position_error"] < info["initial_position_error"], info
    roots = curves.get_positions(fit).reshape(-1, POINTS, 3)[:, 0]
    assert len(roots) == info["used"]
    nearest = np.array([np.linalg.norm(groom_roots - r, axis=1).min() for r in roots])
    assert nearest.max() < 1e-4, "the fitted hair must grow from the groom's own roots on the user's head"


def test_fit_to_curves_on_a_user_head_refuses_a_groom_off_its_scalp(addon, cache, tmp_path):
    import perm
    from perm_hair import api, hair
    tiny = str(tmp_path / "tiny.safetensors")
    perm.Model.random("tiny", seed=3).save(tiny)
    V, F = _our_head_arrays()
    user = _mesh_object("Client", V * 1.1, F)
    groom = hair.bake(api.generate(roots=ROOTS, points=POINTS, model_path=tiny, surface=user))
    groom.location = (0.0, 0.0, 0.6)  # 0.6 m above the head it says it grows on
    _select_only(groom)
    n = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="not on the scalp of 'Client'"):
        bpy.ops.perm.fit_curves(synchronous=True, model_path=tiny, steps=5)
    assert len(bpy.data.objects) == n


SHIPPED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "models",
                       "perm_compact.safetensors")


def _similar_head(scale=1.2, degrees=-30.0, shift=(0.1, 0.4, 0.1)):
    """Our head turned, scaled and moved: (the mesh object, the 4x4 of the transform)."""
    V, F = _our_head_arrays()
    a = np.radians(degrees)
    U = np.eye(4)
    U[:3, :3] = scale * np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    U[:3, 3] = shift
    return _mesh_object("Client", V @ U[:3, :3].T + U[:3, 3], F), U


def _camera_at(matrix, size=(96, 96)):
    """A 50 mm camera at `matrix` (4x4) times the pose in front of our head (looking along +Y at the face)."""
    from mathutils import Matrix
    cam = bpy.data.objects.new("Fit Camera", bpy.data.cameras.new("Fit Camera"))
    bpy.context.scene.collection.objects.link(cam)
    front = Matrix.Translation((0.0, -0.75, 0.05)) @ Matrix.Rotation(np.pi / 2, 4, "X")
    cam.matrix_world = Matrix(np.asarray(matrix).tolist()) @ front
    sc = bpy.context.scene
    sc.camera = cam
    sc.render.resolution_x, sc.render.resolution_y = size
    sc.render.resolution_percentage = 100
    return cam


def _mask(obj, directory):
    from perm_hair import fit_ops
    _select_only(obj)
    assert bpy.ops.perm.render_conditions(directory=str(directory)) == {"FINISHED"}
    return fit_ops.load_image(os.path.join(str(directory), "mask.png"), "mask")[..., 0] > 127


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_render_conditions_on_a_user_head_see_what_the_camera_sees_on_ours(addon, cache, tmp_path):
    """The same hairstyle on our head and on a turned, scaled copy of it, each seen by the camera moved with the
    head, gives the same mask: the camera, hair and occluder are in the user head's frame."""
    from perm_hair import api
    user, U = _similar_head()
    args = dict(seed_theta=7, seed_beta=2, roots=4000, points=POINTS, model_path=SHIPPED)
    on_user = api.generate(surface=user, **args)
    on_ours = api.generate(**args)
    cam = _camera_at(U)
    m_user = _mask(on_user, tmp_path / "user")
    from mathutils import Matrix
    cam.matrix_world = Matrix.Translation((0.0, -0.75, 0.05)) @ Matrix.Rotation(np.pi / 2, 4, "X")
    m_ours = _mask(on_ours, tmp_path / "ours")
    assert m_user.sum() > 200 and m_ours.sum() > 200
    assert _iou(m_user, m_ours) > 0.93, "IoU %.3f" % _iou(m_user, m_ours)
    # A camera looking away from the user's head is refused.
    cam.matrix_world = Matrix(np.asarray(U).tolist()) @ Matrix.Translation((0.0, -0.75, 0.05)) @ \
        Matrix.Rotation(-np.pi / 2, 4, "X")
    with pytest.raises(RuntimeError, match="looks away|outside"):
        _mask(on_user, tmp_path / "away")


def test_fit_to_image_on_a_user_head_raises_iou_and_keeps_the_roots(addon, cache, tmp_path):
    from perm_hair import api, hair
    user, U = _similar_head()
    _camera_at(U)
    other = api.generate(surface=user, seed_theta=11, seed_beta=12, truncation=1.0, theta_sliders=[2.5, -2.5, 2.0],
                         roots=1000, points=POINTS, model_path=SHIPPED)
    target = _mask(other, tmp_path / "target")
    bpy.data.objects.remove(other)
    mask_png = os.path.join(str(tmp_path / "target"), "mask.png")
    obj = api.generate(surface=user, seed_theta=3, seed_beta=4, roots=1000, points=POINTS, model_path=SHIPPED)
    th0, _, r0 = hair.get_latents(obj)
    _select_only(obj)
    assert bpy.ops.perm.fit_image(image_path=mask_png, mask_path=mask_png, synchronous=True, warmup_steps=12,
                                  steps=4, learning_rate=0.03, orientation_weight=0.0,
                                  penetration=False) == {"FINISHED"}
    fit = json.loads(obj["perm_fit"])
    assert fit["initial"]["iou"] < 0.95 and fit["best"]["iou"] > fit["initial"]["iou"] + 0.01, fit
    th, _, r = hair.get_latents(obj)
    assert not np.array_equal(th, th0) and np.array_equal(r, r0) and obj.data.surface == user
    # The fitted hair, rendered on the user's head, is nearer the target than where it started.
    # (fitted on ours through the similarity: on a copy of our head that is what the user's camera sees)
    after = _iou(_mask(obj, tmp_path / "after"), target)
    assert after > fit["initial"]["iou"] + 0.8 * (fit["best"]["iou"] - fit["initial"]["iou"]), (after, fit)


def test_registering_a_mesh_runs_in_a_worker_and_a_cancel_leaves_the_mesh_as_it_was(addon, cache):
    """Add Perm Hair on a mesh seen for the first time registers it as a background job (progress, Esc): a
    cancel adds nothing and leaves the mesh untouched; a registration done in a worker thread is then found in the
    cache and the add is immediate."""
    from perm_hair import scene
    from perm_hair.core import fitting
    V, F = _our_head_arrays()
    user = _mesh_object("Fresh", V * 0.9, F)
    inputs = scene.HeadInputs(user)
    assert inputs.cached() is None
    _select_only(user)
    assert bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS, cancel_after=1) == {"CANCELLED"}
    assert not [o for o in bpy.data.objects if o.type == "CURVES"]
    assert scene.UV_MAP not in user.data.uv_layers and "perm_head_key" not in user
    assert not os.path.isdir(os.path.join(str(cache), "perm_hair", "heads")) or \
        not os.listdir(os.path.join(str(cache), "perm_hair", "heads"))
    stages = []
    job = fitting.FitJob(lambda progress, cancel: inputs.register(
        lambda stage, done: (stages.append(stage), progress(done, stage), not cancel.is_set())[-1])).start()
    assert job.join(120.0) and job.error is None, job.error
    assert "orientation" in stages and inputs.cached() is not None
    _select_only(user)
    assert bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS) == {"FINISHED"}
    assert bpy.context.view_layer.objects.active.data.surface == user
    assert user["perm_head_key"] == job.result.key


def _inside_share(obj, pts):
    """Share of the points (N, 3), object space, more than 2 mm inside the mesh object (Blender's BVH)."""
    from mathutils.bvhtree import BVHTree
    co = np.array([v.co[:] for v in obj.data.vertices])
    bvh = BVHTree.FromPolygons(co.tolist(), [list(p.vertices) for p in obj.data.polygons])
    inside = 0
    for p in pts:
        loc, normal, _, dist = bvh.find_nearest(p.tolist())
        if dist > 1e-4 and np.dot(np.asarray(p) - np.asarray(loc), np.asarray(normal)) < -2e-3:
            inside += 1
    return inside / max(len(pts), 1), bvh


def test_suzanne_gets_hair_on_top_of_her_head_with_the_scene_up(addon, cache):
    """Blender's monkey, a stress case (no human head): registered with the scene's up (+Z) and front (-Y), hair
    on its crown, roots on the mesh, the hair outside it."""
    from perm_hair import curves
    bpy.ops.mesh.primitive_monkey_add(size=0.25)
    monkey = bpy.context.view_layer.objects.active
    mod = monkey.modifiers.new("smooth", "SUBSURF")
    mod.levels = 2
    bpy.ops.object.modifier_apply(modifier="smooth")
    _select_only(monkey)
    assert bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS) == {"FINISHED"}
    hair = bpy.context.view_layer.objects.active
    assert hair.data.surface == monkey
    from perm_hair import scene
    reg = scene.head_of(monkey).user.registration
    assert reg["up"] == "z", reg["text"]
    pts = curves.get_positions(hair).reshape(ROOTS, POINTS, 3)
    share, bvh = _inside_share(monkey, pts[:, 1:].reshape(-1, 3)[::5])
    assert share <= 0.005, "%.2f %% of the hair inside the monkey" % (100 * share)
    assert max(bvh.find_nearest(r.tolist())[3] for r in pts[:, 0]) < 1e-3
    # On the crown: roots above the eyes, none on the face (Suzanne looks along -Y).
    roots = pts[:, 0]
    # Suzanne spans y -0.10 (face) .. 0.10, z -0.12 .. 0.12, x +-0.17 (ears). The hair: on her crown and back,
    # as much on her left as on her right (she faces -Y: the scene's front, the registration's facing hint).
    assert np.median(roots[:, 2]) > 0.04 and (roots[:, 1] < -0.08).mean() < 0.02
    assert abs(np.median(roots[:, 0])) < 0.02, "the hair sits to one side: %.3f" % np.median(roots[:, 0])


def test_the_scene_up_is_the_registration_up_hint_for_a_turned_y_up_mesh(addon, cache):
    """A Y-up mesh (as some importers leave it) under a 90-degree object rotation: the scene's up in its object
    space is +Y, so the registration is told Y-up; the same data unrotated is left to the automatic choice."""
    from perm_hair import scene
    V, F = _our_head_arrays()
    yup = np.stack([V[:, 0], V[:, 2], -V[:, 1]], 1)  # (x, y, z) -> (x, z, -y): +Z up becomes +Y up
    user = _mesh_object("Imported", yup, F)
    user.rotation_euler = (np.pi / 2, 0.0, 0.0)
    bpy.context.view_layer.update()
    assert scene.up_axis(user) == "y"
    _select_only(user)
    assert bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS) == {"FINISHED"}
    assert scene.head_of(user).user.registration["up"] == "y"
    user.rotation_euler = (np.pi / 4, 0.0, 0.0)
    bpy.context.view_layer.update()
    assert scene.up_axis(user) == "auto"
