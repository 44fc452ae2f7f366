"""What an adversarial mesh audit (session 25) found in reading a container a user brings: OBJ
files trimesh misreads (a byte-order mark, relative indices, a vertex line short of a number),
URDFs read as another container (two visual meshes, the first taken; an origin's turn ignored;
`file://` and ROS `package://` paths not found) or refused naming the wrong problem, and a big
mesh whose cavity grid took minutes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from test_external import open_cup

from ballpit.datasets import external
from ballpit.datasets.external import ExternalMeshError, read_turned
from ballpit.record.inspect import _components as _inspect_components

from conftest import refused


@pytest.fixture(scope="module")
def cup_text() -> str:
    return trimesh.exchange.obj.export_obj(open_cup(0.04, 0.08, segments=12), include_normals=False,
                                           include_texture=False)


@pytest.fixture(scope="module")
def cup(tmp_path_factory, cup_text) -> Path:
    path = tmp_path_factory.mktemp("meshes") / "cup.obj"
    path.write_text(cup_text)
    return path


def _same_mesh(a: trimesh.Trimesh, b: trimesh.Trimesh) -> bool:
    return np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def _relative(text: str) -> str:
    """`text` (an OBJ of `v` and `f` lines) with every face's indices relative to its line."""
    out, seen = [], 0
    for line in text.splitlines():
        words = line.split()
        if words and words[0] == "v":
            seen += 1
        if words and words[0] == "f":
            line = "f " + " ".join(str(int(w.split("/")[0]) - seen - 1) for w in words[1:])
        out.append(line)
    return "\n".join(out) + "\n"


def test_a_byte_order_mark_is_read_past(cup, cup_text, tmp_path):
    """The mark hid the first vertex, and a face then named one that was not there."""
    marked = tmp_path / "bom.obj"
    plain = "".join(line + "\n" for line in cup_text.splitlines() if not line.startswith("#"))
    assert plain.startswith("v ")  # the mark right before the first vertex, as the audit's file had it
    marked.write_bytes(b"\xef\xbb\xbf" + plain.encode())
    assert _same_mesh(read_turned(marked), read_turned(cup))


def test_relative_indices_name_the_vertices_defined_so_far(cup, cup_text, tmp_path):
    """OBJ's -1 is the last vertex defined before the face; trimesh took the file's last. One cup
    became one triangle 384 times over ("is flat"), two cups in one file became the second twice."""
    one = tmp_path / "relative.obj"
    one.write_text(_relative(cup_text))
    assert _same_mesh(read_turned(one), read_turned(cup))
    def shifted(line: str) -> str:  # a vertex line 0.15 m along x
        if not line.startswith("v "):
            return line
        _, x, y, z = line.split()
        return f"v {float(x) + 0.15} {y} {z}"

    moved = "\n".join(shifted(line) for line in cup_text.splitlines())
    two = tmp_path / "two.obj"
    two.write_text(_relative(cup_text) + _relative(moved))
    mesh = external._read_mesh(two)  # as read: the world refuses two objects (`check_one_object`)
    single = read_turned(cup)
    assert len(mesh.faces) == 2 * len(single.faces) and len(np.unique(mesh.faces)) == 2 * len(single.vertices)
    assert np.ptp(mesh.vertices[:, 0]) == pytest.approx(np.ptp(single.vertices[:, 0]) + 0.15)


def test_relative_indices_on_a_continued_line_and_ones_that_name_nothing(tmp_path):
    """trimesh joins a line ending in a backslash to the next before it parses; an index before
    the first vertex would be taken as another vertex (0 as the first, -1 as the file's last)."""
    cube = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    def text(shift: float) -> str:
        vs = "".join(f"v {x + shift} {y} {z}\n" for x, y, z in cube.vertices)
        return vs + "".join(f"f {a - 8} {b - 8} \\\n {c - 8}\n" for a, b, c in cube.faces)
    continued = tmp_path / "continued.obj"
    continued.write_text(text(0.0) + text(0.3))
    mesh = external._read_mesh(continued)
    xs = mesh.vertices[mesh.faces][:, :, 0]
    assert len(mesh.faces) == 24 and not (np.ptp(xs, axis=1) > 0.15).any()  # no face spans both cubes
    nothing = tmp_path / "nothing.obj"
    nothing.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf -1 -2 -9\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    with pytest.raises(ExternalMeshError, match="line 5's face names v -9, and only 4 are defined before it"):
        read_turned(nothing)


def test_a_vertex_line_short_of_a_number_is_refused_not_an_internal_error(cli, cup_text, tmp_path):
    lines = cup_text.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("v "))
    lines[first] = "v 0.04 0.05"
    bad = tmp_path / "short.obj"
    bad.write_text("\n".join(lines) + "\n")
    refused(cli("datasets", "inspect", bad), f"{bad}: its vertices are read with 2 coordinates, not 3")


def _urdf(path: Path, *visuals: str, links: int = 1) -> Path:
    body = "".join(f'<link name="l{i}">{"".join(visuals) if i == 0 else visuals[-1]}</link>' for i in range(links))
    path.write_text(f'<robot name="cup">{body}</robot>')
    return path


def _visual(filename: str, rpy: str = "0 0 0") -> str:
    return f'<visual><origin xyz="0.1 0 0" rpy="{rpy}"/><geometry><mesh filename="{filename}"/></geometry></visual>'


def test_a_urdf_of_several_visual_meshes_is_refused_naming_them(cli, cup, tmp_path):
    """The first was read alone, without a word (a handle then had no cavity)."""
    two_links = _urdf(tmp_path / "links.urdf", _visual(str(cup)), links=2)
    refused(cli("datasets", "inspect", two_links), "has 2 visual meshes in 2 links (l0, l1): a container is one rigid mesh")
    one_link = _urdf(tmp_path / "visuals.urdf", _visual(str(cup)), _visual(str(cup)))
    refused(cli("datasets", "inspect", one_link), "has 2 visual meshes in link 'l0'")
    primitive = '<visual><geometry><box size="0.1 0.1 0.01"/></geometry></visual>'
    with_box = _urdf(tmp_path / "box.urdf", _visual(str(cup)), primitive)
    refused(cli("datasets", "inspect", with_box), "has 2 visual shapes (meshes and primitives) in link 'l0'")


def test_a_urdf_visual_origin_turns_its_mesh(cup, tmp_path):
    """URDF's rpy is roll about x, then pitch about y, then yaw about z, all fixed axes:
    R = Rz(yaw) Ry(pitch) Rx(roll), written out here rather than asked of scipy."""
    roll, pitch, yaw = 0.3, -0.5, 1.1
    turned = read_turned(_urdf(tmp_path / "turned.urdf", _visual(str(cup), rpy=f"{roll} {pitch} {yaw}")))
    c, s = np.cos, np.sin
    rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
    ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
    rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
    expected = read_turned(cup).vertices @ (rz @ ry @ rx).T
    np.testing.assert_allclose(turned.vertices, expected, atol=1e-12)
    assert _same_mesh(read_turned(_urdf(tmp_path / "plain.urdf", _visual(str(cup)))), read_turned(cup))


def test_urdf_mesh_paths_a_user_writes_are_found(cup, tmp_path):
    """`file://` URIs, and `package://` in a ROS package's layout (NAME/urdf/x.urdf naming
    package://NAME/meshes/x.obj), were looked for in the wrong place."""
    expected = read_turned(cup)
    assert _same_mesh(read_turned(_urdf(tmp_path / "uri.urdf", _visual(f"file://{cup}"))), expected)
    spaced = tmp_path / "my cups" / "cup.obj"
    spaced.parent.mkdir()
    spaced.write_bytes(cup.read_bytes())
    quoted = f"file://{str(spaced).replace(' ', '%20')}"
    assert _same_mesh(read_turned(_urdf(tmp_path / "quoted.urdf", _visual(quoted))), expected)
    assert _same_mesh(read_turned(_urdf(tmp_path / "host.urdf", _visual(f"file://localhost{cup}"))), expected)
    package = tmp_path / "cup_description"
    (package / "urdf").mkdir(parents=True)
    (package / "meshes").mkdir()
    (package / "meshes" / "cup.obj").write_bytes(cup.read_bytes())
    ros = _urdf(package / "urdf" / "cup.urdf", _visual("package://cup_description/meshes/cup.obj"))
    assert _same_mesh(read_turned(ros), expected)
    beside = _urdf(package / "beside.urdf", _visual("package://other_name/meshes/cup.obj"))
    assert _same_mesh(read_turned(beside), expected)  # beside the URDF without the package's name


@pytest.mark.parametrize("filename,message", [
    ("", "its visual mesh has no filename"),
    ("missing.obj", "its mesh {dir}/missing.obj is not a file"),
    ("other.urdf", "its mesh {dir}/other.urdf is not an OBJ or STL file"),
])
def test_a_urdf_whose_mesh_is_wrong_is_refused_naming_what_is_wrong(cli, tmp_path, filename, message):
    urdf = _urdf(tmp_path / "cup.urdf", _visual(filename))
    refused(cli("datasets", "inspect", urdf), message.format(dir=tmp_path))


def test_a_size_refusal_names_the_urdfs_scale(cup, tmp_path):
    urdf = tmp_path / "tiny.urdf"
    urdf.write_text(f'<robot name="c"><link name="b"><visual><geometry><mesh filename="{cup}" scale="0.01 0.01 0.01"/>'
                    "</geometry></visual></link></robot>")
    with pytest.raises(ExternalMeshError, match="at world.object_scale=1 and the URDF's scale 0.01 0.01 0.01"):
        read_turned(urdf)


def test_a_big_meshs_cavity_grid_has_at_most_120_cells_along_it_and_a_small_ones_is_as_it_was():
    """At 3 mm a 99 cm bucket's grid held 36 million cells and its ray casts ran for minutes.
    Up to 36 cm nothing changes, the decomposition cache's key included."""
    def box(size: float) -> trimesh.Trimesh:
        return trimesh.creation.box(extents=(size, size * 0.8, size * 0.5))

    assert external.cavity_voxel(box(0.99)) == pytest.approx(0.99 / 120)
    for size, voxel in ((0.33, 0.33 / 120), (0.12, 0.0015), (0.36, 0.003), (0.5, 0.5 / 120)):
        assert external.cavity_voxel(box(size)) == pytest.approx(voxel)
    assert external._voxel_setting(box(0.33)) == () and external._voxel_setting(box(0.5)) != ()


def test_inspect_gives_the_size_of_a_mesh_it_cannot_make_a_container_of(cli, tmp_path):
    """It said 0.0 x 0.0 x 0.0 cm whenever the decomposition found no cavity."""
    sphere = tmp_path / "sphere.obj"
    sphere.write_text(trimesh.exchange.obj.export_obj(trimesh.creation.icosphere(subdivisions=2, radius=0.05),
                                                      include_normals=False, include_texture=False))
    result = cli("datasets", "inspect", sphere, "world.decomposition=vhacd")
    assert result.code == 0 and "NOT USABLE" in result.out, result.out
    assert "size        10.0 x 10.0 x 10.0 cm" in result.out, result.out


def test_what_the_first_mesh_reader_read_differently_is_named(cup, cup_text, tmp_path):
    """For a replay of an episode recorded before these fixes (no `mesh_reader` on its card)."""
    assert external.read_differently_before(cup) is None
    assert external.read_differently_before(_urdf(tmp_path / "plain.urdf", _visual(str(cup)))) is None
    marked = tmp_path / "bom.obj"
    marked.write_bytes(b"\xef\xbb\xbf" + cup_text.encode())
    assert "byte-order mark or relative" in external.read_differently_before(marked)
    turned = _urdf(tmp_path / "turned.urdf", _visual(str(cup), rpy="0.2 0 0"))
    assert "origin rpy" in external.read_differently_before(turned)
    assert "finer grid" in external.read_differently_before(cup, scale=5.0)  # 40 cm across
    assert external.read_differently_before(cup, scale=4.0) is None  # 32 cm


def test_a_replay_of_a_mesh_an_older_reader_read_differently_is_refused(cup_text, tmp_path, monkeypatch):
    """Recorded by this reader the card says so and the replay goes on; told the card's reader
    is an older one that read the file otherwise, the re-simulation would not be of the episode."""
    from ballpit.config import Config
    from ballpit.errors import UserError
    from ballpit.log.reader import EpisodeReader
    from ballpit.record.run import eval_specs, record_run
    from ballpit.replay.resim import check_recorded_mesh

    from conftest import tiny_resources

    marked = tmp_path / "bom.obj"
    marked.write_bytes(b"\xef\xbb\xbf" + cup_text.encode())
    monkeypatch.setenv("BALLPIT_CACHE_DIR", str(tmp_path / "cache"))
    overrides = ["episode.grasp=ground_truth", "perception.backend=oracle", "episode.duration_s=2",
                 f"world.object_mesh={marked}", "world.decomposition=vhacd"]
    record_run(tmp_path / "run", Config().override(overrides), eval_specs("mug", 1, seed=3), progress=False,
               resources=tiny_resources(0, overrides))
    (episode,) = (tmp_path / "run" / "episodes").glob("*.mcap")
    log = EpisodeReader(episode)
    assert dict(log.card.extra)["mesh_reader"] == external.MESH_READER
    check_recorded_mesh(log)  # the reader that recorded it
    monkeypatch.setattr(external, "MESH_READER", "3")
    with pytest.raises(UserError, match="was recorded by a ballpit that read .* into another container .*byte-order mark"):
        check_recorded_mesh(log)


def test_index_zero_is_refused_naming_its_line(tmp_path):
    """OBJ counts vertices from 1; trimesh read `f 0 1 2` as a triangle of vertices 1, 1, 2."""
    zero = tmp_path / "zero.obj"
    zero.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 0/1 2/1 4/1\nf 1 3 4\nf 2 3 4\n")
    with pytest.raises(ExternalMeshError, match="line 6's face names vertex 0, and OBJ counts vertices from 1"):
        read_turned(zero)
    commented = tmp_path / "commented.obj"  # a 0 in a comment is no index (trimesh reads no comment there)
    commented.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3 # face 0\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    with pytest.raises(ExternalMeshError, match="cannot read mesh .*: ValueError: invalid literal"):
        read_turned(commented)


def _soup(mesh: trimesh.Trimesh, rng: np.random.Generator) -> trimesh.Trimesh:
    """`mesh` as a triangle soup (no shared vertices), a third of its faces turned, 5 % twice."""
    faces = np.asarray(mesh.faces).copy()
    flip = rng.uniform(size=len(faces)) < 1 / 3
    faces[flip] = faces[flip][:, ::-1]
    faces = np.vstack([faces, faces[rng.uniform(size=len(faces)) < 0.05]])
    return trimesh.Trimesh(np.asarray(mesh.vertices)[faces.reshape(-1)], np.arange(3 * len(faces)).reshape(-1, 3),
                           process=False)


def test_parts_are_counted_through_shared_positions_not_edges():
    """A duplicated face makes its edges non-manifold, and trimesh's face adjacency leaves those
    out: inspect counted 1152 components for one cup stored as a soup with duplicates."""
    cup = open_cup(0.04, 0.08, segments=12, handle=True)
    soup = _soup(cup, np.random.default_rng(0))
    assert len(trimesh.graph.connected_components(trimesh.Trimesh(soup.vertices, soup.faces).face_adjacency,
                                                  nodes=np.arange(len(soup.faces)))) > 2  # the old count
    for mesh in (cup, soup):
        parts = external.mesh_parts(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        assert (parts.components, parts.objects) == (2, 1)  # the cup, and its handle modelled apart
        assert _inspect_components(mesh)[1] == 2  # what `datasets inspect` reports


def test_a_file_of_two_containers_is_refused_and_one_with_a_handle_apart_is_not(cli, cup_text, tmp_path):
    """Two cups side by side were welded into one container, the second taken for the first's
    handle. A handle modelled apart from its body (not touching it) is one container."""
    cup = open_cup(0.04, 0.08, segments=12)
    beside = cup.copy()
    beside.apply_translation((0.15, 0.0, 0.0))
    two = tmp_path / "two cups.obj"
    two.write_text(trimesh.exchange.obj.export_obj(trimesh.util.concatenate([cup, beside]), include_normals=False,
                                                   include_texture=False))
    refused(cli("datasets", "inspect", two), f"{two} holds 2 separate objects (the two largest 8 and 8 cm across, "
            "their centres 15 cm apart, not touching)")
    saucer = trimesh.creation.cylinder(radius=0.07, height=0.01)
    saucer.apply_translation((0.0, 0.0, -0.005 - 0.001))  # 1 mm under the cup: touching, one object
    on_saucer = tmp_path / "on_saucer.obj"
    on_saucer.write_text(trimesh.exchange.obj.export_obj(trimesh.util.concatenate([cup, saucer]), include_normals=False,
                                                         include_texture=False))
    assert external.mesh_parts(read_turned(on_saucer).vertices, read_turned(on_saucer).faces).objects == 1
    apart = tmp_path / "apart.obj"
    apart.write_text(trimesh.exchange.obj.export_obj(open_cup(0.04, 0.08, segments=12, handle=True),
                                                     include_normals=False, include_texture=False))
    assert len(read_turned(apart).faces) == len(open_cup(0.04, 0.08, segments=12, handle=True).faces)


@pytest.mark.parametrize("tilt_deg, falls", [(15.0, False), (25.0, True)])
def test_inspect_calls_a_container_fallen_when_an_episode_would(monkeypatch, tilt_deg, falls):
    """inspect said FALLS OVER above 10 deg, where an episode's scene check refuses above 20: a
    mesh settling at 15 deg was called unusable and ran its episodes."""
    from ballpit.config import Config
    from ballpit.errors import SceneError
    from ballpit.record import inspect, runner
    from ballpit.record.scene import container_for
    from ballpit.record.world import World

    monkeypatch.setattr(World, "container_tilt", lambda self: np.deg2rad(tilt_deg))
    config = Config()
    container = container_for(config.world, 0)
    report = inspect.MeshReport(path="x", extents_m=np.zeros(3), faces=0, watertight=True, winding_consistent=True,
                                components=1, up_axis="+z", up_detected=False, cavity_by_axis_ml={}, decomposition="")
    inspect._settle(config, container, report)
    assert report.upright_tilt_deg == pytest.approx(tilt_deg)
    assert ("falls over" in report.problem) == falls
    assert any(line.startswith("settled") and ("FALLS OVER" in line) == falls for line in report.lines())
    scene = runner.plan_scene(config.world, container, 0)
    with World(config.world, container, scene) as world:
        world.settle()
        if falls:
            with pytest.raises(SceneError, match="fell over"):
                runner._check_settled(world)
        else:
            runner._check_settled(world)


def test_inspect_of_a_missing_mesh_says_so(cli, tmp_path):
    """It said "cannot read mesh ...: ValueError: string is not a file"."""
    refused(cli("datasets", "inspect", tmp_path / "nope.obj"), f"{tmp_path / 'nope.obj'}: no such mesh file")
    refused(cli("datasets", "inspect", tmp_path), f"{tmp_path} is not a file")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1, 1, allow_nan=False), min_size=3, max_size=9),
       st.lists(st.lists(st.integers(0, 120), min_size=3, max_size=4), min_size=1, max_size=5),
       st.sampled_from(["{:.8f}", "{:.3f}", "{:g}"]), st.sampled_from(["{}", "{}/1", "{}//1", "{}/1/1"]),
       st.sampled_from([" ", "\t", "  "]), st.sampled_from(["0", "00", "+0", "-0"]))
def test_the_zero_prefilter_never_misses_a_face_naming_vertex_0(coords, faces, number, corner, space, zero):
    """`_may_name_zero` lets the exact (slow) check be skipped: it says True for every file the
    exact check refuses, and False for files of fixed-point floats and indices from 1."""
    vertices = "".join("v" + space + space.join(number.format(c) for c in coords[i:i + 3]) + "\n"
                       for i in range(0, len(coords) - 2, 3))
    body = "".join("f" + space + space.join(corner.format(zero if i == 0 else i) for i in face) + "\n" for face in faces)
    data = (vertices + body).encode()
    if any(0 in face for face in faces):
        assert external._may_name_zero(data)
        with pytest.raises(ExternalMeshError, match="names vertex 0"):
            external._obj_rewritten(Path("x.obj"), data)
    elif number != "{:g}":  # "%g" writes 0 as "0", a token of zeros: then True is no miss
        assert not external._may_name_zero(data)
