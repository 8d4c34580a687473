"""A package's parameter files are found through the installed package (ament index, the
distribution's data files, an editable install's project), not through the source tree."""

import json
from importlib import metadata

import pytest

from iiwa_common import package_files

PACKAGE = "stiffness_node"

NODES = ("perturbation", "recorder")


@pytest.fixture(scope="module")
def shipped():
    """The parameter files as this venv has them installed (an editable install)."""
    folder = package_files.config_dir(PACKAGE)
    return {node: (folder / f"{node}.yaml").read_text() for node in NODES}


@pytest.fixture
def no_ament(monkeypatch):
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)


def write_config(folder, shipped):
    folder.mkdir(parents=True)
    for node, text in shipped.items():
        (folder / f"{node}.yaml").write_text(text)
    return folder


def fake_distribution(monkeypatch, site, record=(), direct_url=None):
    """Make ``metadata.distribution('stiffness_node')`` answer from a dist-info in ``site``."""
    dist_info = site / "stiffness_node-0.1.0.dist-info"
    dist_info.mkdir(parents=True)
    (dist_info / "METADATA").write_text("Metadata-Version: 2.1\nName: stiffness_node\n")
    (dist_info / "RECORD").write_text("".join(f"{path},,\n" for path in record))
    if direct_url is not None:
        (dist_info / "direct_url.json").write_text(json.dumps(direct_url))
    real = metadata.distribution

    def distribution(name):
        return metadata.PathDistribution(dist_info) if name == "stiffness_node" else real(name)

    monkeypatch.setattr(package_files.metadata, "distribution", distribution)


def ament_install(prefix, monkeypatch, shipped):
    """A colcon install prefix on AMENT_PREFIX_PATH: the package's index marker and its share."""
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / "stiffness_node"
    marker.parent.mkdir(parents=True)
    marker.write_text("")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    return write_config(prefix / "share" / "stiffness_node" / "config", shipped)


def test_the_ament_index_share_directory_comes_first(tmp_path, monkeypatch, shipped):
    config = ament_install(tmp_path / "install" / "stiffness_node", monkeypatch, shipped)
    assert package_files.config_dir(PACKAGE) == config
    assert package_files.config_file(PACKAGE, "recorder.yaml") == config / "recorder.yaml"


def test_a_pip_install_is_found_by_its_data_files(tmp_path, monkeypatch, no_ament, shipped):
    """A wheel install: the data files sit in <prefix>/share, listed relative to site-packages."""
    prefix = tmp_path / "venv"
    config = write_config(prefix / "share" / "stiffness_node" / "config", shipped)
    site = prefix / "lib" / "python3.11" / "site-packages"
    record = [f"../../../share/stiffness_node/config/{node}.yaml" for node in NODES]
    fake_distribution(monkeypatch, site, ["stiffness_node/__init__.py", *record])
    assert package_files.config_dir(PACKAGE) == config.resolve()
    assert (
        package_files.config_file(PACKAGE, "perturbation.yaml").read_text()
        == shipped["perturbation"]
    )


def test_an_editable_install_is_found_by_its_project_folder(
    tmp_path, monkeypatch, no_ament, shipped
):
    """The project moved elsewhere: the finder follows the install, not this source file."""
    project = tmp_path / "elsewhere" / "stiffness_node"
    config = write_config(project / "config", shipped)
    url = {"url": project.as_uri(), "dir_info": {"editable": True}}
    fake_distribution(monkeypatch, tmp_path / "site", direct_url=url)
    assert package_files.config_dir(PACKAGE) == config


def test_nothing_installed_is_one_clear_error(tmp_path, monkeypatch, no_ament):
    url = {"url": "https://example.invalid/stiffness_node.tar.gz", "dir_info": {}}
    fake_distribution(monkeypatch, tmp_path / "site", direct_url=url)
    with pytest.raises(FileNotFoundError, match="no config folder of stiffness_node") as caught:
        package_files.config_dir(PACKAGE)
    assert "ament index (none), installed distribution (none)" in str(caught.value)
    with pytest.raises(FileNotFoundError):
        package_files.config_file(PACKAGE, "recorder.yaml")


def test_a_missing_file_is_named(tmp_path, monkeypatch, shipped):
    config = ament_install(tmp_path / "install", monkeypatch, shipped)
    with pytest.raises(FileNotFoundError, match=f"{config / 'teleop.yaml'} is not installed"):
        package_files.config_file(PACKAGE, "teleop.yaml")
