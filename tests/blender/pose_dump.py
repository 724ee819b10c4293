"""What the Blender import scripts share: where Blender puts every bone's head, frame by frame, written as
.npy without numpy (Blender's Python may not see it: the header is built by hand) with the bone names beside.
Imported by tests/blender/import_bvh.py and import_gltf.py (their directory is put on sys.path)."""
import struct
import sys
import traceback


def save_npy(path, values, shape, opener=open):
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (%s), }" % "".join("%d, " % d for d in shape)
    pad = 64 - (10 + len(header) + 1) % 64
    header = header + " " * pad + "\n"
    with opener(path, "wb") as f:
        f.write(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode("latin1"))
        f.write(struct.pack("<%dd" % len(values), *values))


def dump_bone_heads(bpy, arm, first_frame, frames, out, to_axes=lambda p: (p.x, p.y, p.z), opener=open):
    """OUT.npy: float64 [frames, bones, 3], the world position of each pose bone's head at Blender frames
    first_frame .. first_frame + frames - 1, through to_axes; OUT.npy.names.txt: the bone names."""
    names = [b.name for b in arm.pose.bones]
    scene = bpy.context.scene
    values = []
    for f in range(frames):
        scene.frame_set(first_frame + f)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        ev = arm.evaluated_get(depsgraph)
        world = ev.matrix_world
        for name in names:
            values.extend(to_axes(world @ ev.pose.bones[name].head))
    save_npy(out, values, (frames, len(names), 3), opener)
    with opener(out + ".names.txt", "w") as f:
        f.write("\n".join(names) + "\n")
    return names


def run(main, script):
    """Runs main(); a Python error makes Blender exit non-zero (with --python-exit-code 1) instead of going on."""
    try:
        main()
    except SystemExit:
        raise
    except Exception as e:
        traceback.print_exc()
        sys.exit("%s failed: %s" % (script, e))
