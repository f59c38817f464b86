"""``tosm_check --plot``: the support-polygon picture and the geometry it draws."""

from pathlib import Path
import struct

import numpy as np
import pytest
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.offline.check import main, plot_posture, standard_cases
from tosm_monitor.offline.plots import plot_support_polygon, support_polygon_view
from tosm_monitor.resources import robot_config_path
import yaml

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ROOT / 'config' / 'robots'
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def _png_size(path: Path):
    """Check the PNG signature and IHDR chunk; return (width, height) in pixels."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    length, kind = struct.unpack('>I4s', data[8:16])
    assert kind == b'IHDR' and length == 13
    assert data[-12:] == b'\x00\x00\x00\x00IEND\xaeB`\x82'
    return struct.unpack('>II', data[16:24])


def _load(robot):
    model = RobotModel.load(robot_config_path(robot))
    return model, StabilityEvaluator(model)


def _edge_yaml(tmp_path: Path, extra_points) -> Path:
    """Write the reference robot with extra contacts (absolute URDF path) to tmp_path."""
    data = yaml.safe_load((ROBOTS / 'reference_dual_arm.yaml').read_text())
    data['robot']['name'] = 'edge_contacts'
    data['robot']['urdf'] = str((ROBOTS / 'reference_dual_arm.urdf').resolve())
    data['robot']['contacts']['points'] += [list(p) for p in extra_points]
    path = tmp_path / 'edge_contacts.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def _assert_matches_core(model, evaluator, view, posture):
    polygon = evaluator.polygon
    q = model.posture(posture)
    rest = evaluator.evaluate(q=q)
    assert len(view.axes) == polygon.n_axes
    for k, axis in enumerate(view.axes):
        assert axis.number == k + 1                      # 1-based, tosm_check's order
        start, end = polygon.edge(k)
        np.testing.assert_array_equal(axis.start, start)
        np.testing.assert_array_equal(axis.end, end)
        np.testing.assert_array_equal(view.contacts[axis.start_contact], start)
        np.testing.assert_array_equal(view.contacts[axis.end_contact], end)
        # the view's own evaluation of the same state: equal to rounding
        assert axis.margin == pytest.approx(rest.margins[k], abs=1e-12)
        assert axis.tom == pytest.approx(rest.tom[k], rel=1e-12, abs=1e-9)
        # The label sits outside the polygon, next to its own edge.
        label = np.append(axis.label_position, start[2])
        distances = polygon.edge_distances(label)
        assert distances[k] < 0.0 and int(np.argmin(distances)) == k
    np.testing.assert_array_equal(view.vertices, polygon.vertices)
    assert view.vertices.shape[0] == len(view.vertex_label_positions)
    # Axis 1 starts at the first contact given that is a hull vertex.
    assert view.axes[0].start_contact == min(polygon.vertex_indices)
    # Dropped contacts: exactly the contacts that are not hull vertices, in config order.
    vertices = {tuple(v) for v in polygon.vertices}
    expected = [k for k, c in enumerate(polygon.contacts) if tuple(c) not in vertices]
    assert [c.index for c in view.dropped] == expected
    for contact in view.dropped:
        np.testing.assert_array_equal(contact.point, polygon.contacts[contact.index])
    # Centre of mass: Pinocchio's, projected along gravity = ZMP at rest (flat ground).
    np.testing.assert_allclose(view.com, evaluator.center_of_mass(q), atol=1e-12)
    np.testing.assert_allclose(view.com_ground[:2], view.com[:2], atol=1e-9)
    np.testing.assert_allclose(view.com_ground, rest.zmp, atol=1e-9)
    np.testing.assert_allclose(view.rest.zmp, rest.zmp, atol=1e-12)
    assert view.tom_norm == evaluator.tom_norm


@pytest.mark.parametrize('robot', ['reference_dual_arm', 'tiago_dual'])
def test_view_matches_core(robot):
    model, evaluator = _load(robot)
    posture = plot_posture(model)
    assert posture == 'home'                             # both robots' TOM_norm posture
    cases = standard_cases(model)                        # every posture: the view picks its own
    view = support_polygon_view(model, evaluator, posture, cases)
    _assert_matches_core(model, evaluator, view, posture)
    assert view.dropped == ()                            # every contact is a hull vertex
    labels = [label for label, _ in view.dynamic]
    assert labels == [name.split(', ', 1)[1] for name, _ in standard_cases(model, [posture])
                      if 'at rest' not in name]
    label = next(label for label in labels if 'braking' in label)
    braking = dict(view.dynamic)[label]
    case = dict(standard_cases(model, [posture]))[f'{posture}, {label}']
    np.testing.assert_allclose(braking.zmp, evaluator.evaluate(**case).zmp, atol=1e-12)
    # Braking forward moves the ZMP forward, towards the front axes.
    assert braking.zmp[0] > view.rest.zmp[0] + 0.05


def test_reference_numbering():
    model, evaluator = _load('reference_dual_arm')
    view = support_polygon_view(model, evaluator, 'home')
    starts = [tuple(np.round(a.start[:2], 3)) for a in view.axes]
    assert starts == [(0.604, 0.0), (0.0, 0.604), (-0.604, 0.0), (0.0, -0.604)]
    assert [a.start_contact for a in view.axes] == [0, 1, 2, 3]


def test_tiago_numbering():
    model, evaluator = _load('tiago_dual')
    view = support_polygon_view(model, evaluator, 'home')
    links = [view.contact_names[a.start_contact] for a in view.axes]
    assert links == ['wheel_left_link', 'caster_back_left_2_link', 'caster_back_right_2_link',
                     'wheel_right_link', 'caster_front_right_2_link', 'caster_front_left_2_link']


def test_contact_on_edge_and_inside_are_dropped(tmp_path):
    midpoint = (0.302, 0.302, 0.0)          # middle of the edge p1 -> p2 (axis 1)
    inside = (-0.1, -0.2, 0.0)
    path = _edge_yaml(tmp_path, [midpoint, inside])
    model, evaluator = _load(str(path))
    assert list(evaluator.polygon.vertex_indices) == [0, 1, 2, 3]
    view = support_polygon_view(model, evaluator, 'home', standard_cases(model, ['home']))
    _assert_matches_core(model, evaluator, view, 'home')
    assert [(c.index, c.on_axis) for c in view.dropped] == [(4, 1), (5, None)]
    np.testing.assert_array_equal(view.dropped[0].point, midpoint)
    assert view.contact_names[4] == 'contact 5'
    out = tmp_path / 'edge.png'
    plot_support_polygon(out, model, evaluator, 'home', standard_cases(model, ['home']))
    assert 1_000 < out.stat().st_size < 100_000


@pytest.mark.parametrize('robot', ['reference_dual_arm', 'tiago_dual'])
def test_cli_writes_png(robot, tmp_path, capsys):
    out = tmp_path / 'out.png'
    assert main(['--robot', robot, '--plot', str(out)]) == 0
    assert f'wrote {out}' in capsys.readouterr().out
    width, height = _png_size(out)
    assert 500 <= width <= 800 and 500 <= height <= 900
    assert 5_000 < out.stat().st_size < 100_000


def test_cli_default_name_and_json(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(['--plot', '--json', '--posture', 'zero']) == 0
    captured = capsys.readouterr()
    assert captured.out.lstrip().startswith('{')         # the JSON stays clean
    assert 'wrote reference_dual_arm_axes.png' in captured.err
    _png_size(tmp_path / 'reference_dual_arm_axes.png')


def test_cli_edge_config(tmp_path, capsys):
    path = _edge_yaml(tmp_path, [(0.302, 0.302, 0.0)])
    out = tmp_path / 'edge.png'
    assert main(['--robot', str(path), '--plot', str(out)]) == 0
    _png_size(out)


def test_cli_errors_exit_2(tmp_path, capsys):
    broken = tmp_path / 'broken.yaml'
    data = yaml.safe_load((ROBOTS / 'reference_dual_arm.yaml').read_text())
    data['robot']['urdf'] = str((ROBOTS / 'reference_dual_arm.urdf').resolve())
    data['robot']['arms'][0]['payload']['mass'] = -1.0
    broken.write_text(yaml.safe_dump(data))
    out = tmp_path / 'never.png'
    assert main(['--robot', str(broken), '--plot', str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'mass must be >= 0' in err
    assert not out.exists()
    assert main(['--plot', str(tmp_path / 'no' / 'such' / 'folder.png')]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
