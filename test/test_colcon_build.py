"""Build the package with colcon (ament_python) and run its executable like `ros2 run`."""

import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = 'tosm_monitor'
# What an ament_python build reads: the manifest, setup files, the marker, code and config.
SOURCES = ['package.xml', 'setup.py', 'setup.cfg', 'resource', PKG, 'config', 'bags',
           'launch', 'README.md', 'LICENSE']


def _colcon_cmd():
    for module in ('colcon_core', 'colcon_ros'):
        try:
            __import__(module)
        except ImportError:
            pytest.skip(f'{module} is not importable: colcon (colcon-core, colcon-ros) '
                        'is not installed in this Python environment')
    exe = Path(sys.executable).parent / 'colcon'
    if exe.exists():
        return [str(exe)]
    # colcon-core has no __main__; call its console-script function directly
    return [sys.executable, '-c', 'import sys; from colcon_core.command import main; '
            'sys.exit(main())']


def _site_packages(prefix):
    try:
        from colcon_core.python_install_path import get_python_install_path
        path = Path(get_python_install_path('purelib', {'base': str(prefix)}))
        if path.is_dir():
            return path
    except ImportError:
        pass
    return next(prefix.glob('lib/python3*/site-packages'))


def test_colcon_build_and_ros2_run(tmp_path):
    colcon = _colcon_cmd()
    src = tmp_path / 'src' / PKG
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        elif path.exists():
            shutil.copy2(path, src / name)

    install = tmp_path / 'install'
    env = dict(os.environ)
    env['PATH'] = str(Path(sys.executable).parent) + os.pathsep + env.get('PATH', '')
    env['COLCON_LOG_PATH'] = str(tmp_path / 'log')
    env.pop('COLCON_PREFIX_PATH', None)
    env.pop('COLCON_DEFAULTS_FILE', None)
    env['COLCON_HOME'] = str(tmp_path / 'colcon_home')
    build = subprocess.run(
        colcon + ['build', '--base-paths', str(tmp_path / 'src'),
                  '--build-base', str(tmp_path / 'build'), '--install-base', str(install),
                  '--event-handlers', 'console_direct+', 'console_start_end+'],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, timeout=600)
    assert build.returncode == 0, build.stdout
    assert f'Finished <<< {PKG}' in build.stdout, build.stdout

    prefix = install / PKG
    share = prefix / 'share' / PKG
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'robots').is_dir()
    assert (share / 'config' / 'params' / 'reference_dual_arm.yaml').is_file()
    assert (share / 'bags' / 'reference_reach_brake' / 'metadata.yaml').is_file()
    assert (share / 'launch' / 'tosm_monitor.launch.py').is_file()
    assert (share / 'config' / 'foxglove' / 'tosm_monitor.json').is_file()
    for executable in ('tosm_monitor_node', 'tosm_monitor_lifecycle_node', 'tosm_player',
                       'tosm_demo'):
        assert os.access(prefix / 'lib' / PKG / executable, os.X_OK), executable
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG).is_file()
    assert (_site_packages(prefix) / PKG / 'py.typed').is_file()

    # What `source install/setup.bash` sets for this package, then what `ros2 run` execs.
    run_env = dict(env)
    run_env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        p for p in (str(prefix), env.get('AMENT_PREFIX_PATH')) if p)
    run_env['PYTHONPATH'] = os.pathsep.join(
        p for p in (str(_site_packages(prefix)), env.get('PYTHONPATH')) if p)
    exe = prefix / 'lib' / PKG / 'tosm_check'
    try:
        import ament_index_python  # noqa: F401
    except ImportError:
        pass
    else:  # `ros2 run` finds the prefix through the ament index, then execs lib/<pkg>/<exe>
        lookup = subprocess.run(
            [sys.executable, '-c', 'from ament_index_python.packages import '
             f'get_package_prefix as g; print(g({PKG!r}))'], cwd=tmp_path, env=run_env,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert lookup.returncode == 0, lookup.stdout
        assert Path(lookup.stdout.strip()) == prefix, lookup.stdout
    assert exe.is_file() and os.access(exe, os.X_OK), sorted(
        str(p.relative_to(install)) for p in install.rglob('*'))
    run = subprocess.run(
        [str(exe), '--help'], cwd=tmp_path, env=run_env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, timeout=300)
    assert run.returncode == 0, run.stdout
    # The real job from the install space: the robot config must come from its share folder.
    job = subprocess.run(
        [str(exe), '--posture', 'home'], cwd=tmp_path, env=run_env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, timeout=300)
    assert job.returncode == 0, job.stdout
    assert 'critical axis' in job.stdout, job.stdout
    assert f'config: {share.resolve()}' in job.stdout or f'config: {share}' in job.stdout, \
        job.stdout
    # the installed copy must be the one that ran, not the source tree
    probe = subprocess.run(
        [sys.executable, '-c', f'import {PKG}; print({PKG}.__file__)'], cwd=tmp_path,
        env=run_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert probe.returncode == 0, probe.stdout
    assert Path(probe.stdout.strip()).resolve().is_relative_to(install.resolve()), probe.stdout
