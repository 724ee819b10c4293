"""Import a BVH with Blender's own importer and write where Blender puts every joint, frame by frame.

    blender -b --factory-startup --python-exit-code 1 --python tests/blender/import_bvh.py -- IN.bvh OUT.npy [IN2 OUT2 ...]

Each IN is imported into a fresh empty scene (one Blender start for several files). OUT.npy: float64
[frames, bones, 3], the world position of each pose bone's head (= the BVH joint) at BVH frame f (Blender
frame 1 + f), in the BVH's own axes and units (the import uses an identity axis conversion and scale 1). OUT.npy.names.txt: the bone names, one per line, in the array's order.
tests/motion_bvh_test.cpp compares this with fcm's forward kinematics of the same file.

The .npy is written by tests/blender/pose_dump.py (without numpy).
"""
import builtins
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pose_dump  # noqa: E402

# Debian's Blender 3.4 BVH importer opens the file with mode 'rU', which Python 3.11 rejects ("invalid
# mode"). Drop the 'U' (universal newlines are the default in Python 3); the importer looks open() up
# in builtins at call time, so patching here is enough.
_builtin_open = builtins.open


def _open_without_u(file, mode="r", *args, **kwargs):
    if isinstance(mode, str) and "U" in mode:
        mode = mode.replace("U", "") or "r"
    return _builtin_open(file, mode, *args, **kwargs)


builtins.open = _open_without_u

import bpy  # noqa: E402  (after the open() patch on purpose)
from mathutils import Matrix  # noqa: E402


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    if not argv or len(argv) % 2:
        raise SystemExit("usage: blender -b --python import_bvh.py -- IN.bvh OUT.npy [IN2.bvh OUT2.npy ...]")
    return list(zip(argv[0::2], argv[1::2]))


def count_frames(path):
    with _builtin_open(path, "r") as f:
        for line in f:
            parts = line.split()
            if len(parts) == 2 and parts[0].lower() == "frames:":
                return int(parts[1])
    raise SystemExit("no 'Frames:' line in " + path)


def import_bvh(path):
    kwargs = dict(filepath=path, target="ARMATURE", global_scale=1.0, frame_start=1, use_fps_scale=False,
                  update_scene_fps=False, update_scene_duration=True, use_cyclic=False, rotate_mode="NATIVE",
                  axis_forward="Y", axis_up="Z")  # Y forward, Z up is Blender's own: an identity conversion
    try:
        bpy.ops.import_anim.bvh(**kwargs)
    except AttributeError:  # the add-on is not registered: call its module directly
        from io_anim_bvh import import_bvh as mod
        kwargs.pop("filepath")
        kwargs.pop("axis_forward")
        kwargs.pop("axis_up")
        mod.load(bpy.context, path, global_matrix=Matrix.Identity(4), **kwargs)
    arms = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    if len(arms) != 1:
        raise SystemExit("expected one armature after the import, found %d" % len(arms))
    return arms[0]


def convert(src, out):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    frames = count_frames(src)
    arm = import_bvh(src)
    names = pose_dump.dump_bone_heads(bpy, arm, 1, frames, out, opener=_builtin_open)
    print("import_bvh.py: wrote %d frames x %d bones to %s" % (frames, len(names), out))


def main():
    for src, out in parse_args():
        convert(src, out)


pose_dump.run(main, "import_bvh.py")
