"""Import a .gltf / .glb with Blender's own glTF importer and write where Blender puts every joint, frame by frame.

    blender -b --factory-startup --python-exit-code 1 --python tests/blender/import_gltf.py -- IN FPS OUT.npy [IN2 FPS2 OUT2 ...]

Each IN is imported into a fresh empty scene whose frame rate is FPS (the motion's, so that every glTF key
lands on a whole Blender frame). OUT.npy: float64 [frames, bones, 3], the world position of each pose
bone's head (= the glTF joint node) at each key, converted back from Blender's Z-up to glTF's Y-up axes
((x, y, z)_glTF = (x, z, -y)_Blender), in metres. OUT.npy.names.txt: the bone names, one per line.
tests/motion_bvh_test.cpp compares this with fcm's forward kinematics of the motion that was exported.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pose_dump  # noqa: E402

# Debian's Blender 3.4 glTF importer uses numpy's `np.bool`, an alias NumPy 1.24 (Debian 12's) removed
# ("module 'numpy' has no attribute 'bool'"). Restore the alias (it was the builtin bool) before the
# importer's modules load; nothing else changes.
import numpy

if "bool" not in numpy.__dict__:
    numpy.bool = bool

import bpy  # noqa: E402  (after the numpy alias on purpose)


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    if not argv or len(argv) % 3:
        raise SystemExit("usage: blender -b --python import_gltf.py -- IN.glb FPS OUT.npy [IN2 FPS2 OUT2 ...]")
    return [(argv[k], float(argv[k + 1]), argv[k + 2]) for k in range(0, len(argv), 3)]


def convert(src, fps, out):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = int(round(fps))
    scene.render.fps_base = scene.render.fps / fps
    bpy.ops.import_scene.gltf(filepath=src)
    arms = [o for o in scene.objects if o.type == "ARMATURE"]
    if len(arms) != 1:
        raise SystemExit("expected one armature after importing %s, found %d" % (src, len(arms)))
    arm = arms[0]
    if arm.animation_data is None or arm.animation_data.action is None:
        raise SystemExit("the armature imported from %s has no animation" % src)
    first, last = arm.animation_data.action.frame_range
    frames = int(round(last - first)) + 1
    names = pose_dump.dump_bone_heads(bpy, arm, int(round(first)), frames, out, to_axes=lambda p: (p.x, p.z, -p.y))
    print("import_gltf.py: %s: frames %g..%g, wrote %d frames x %d bones to %s" % (src, first, last, frames, len(names), out))

def main():
    for src, fps, out in parse_args():
        convert(src, fps, out)


pose_dump.run(main, "import_gltf.py")
