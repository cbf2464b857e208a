"""Every config value of every option of every stage, through the engine's key contract.

For each option, a small real graph is planned (the built-in scene at 8 views, or a few
views of ../shared/data), with the data-dependent parts (the view selection) computed once.
Then each value of the option's schema is changed, one at a time, and the graph is planned
again (dry run).  The tasks whose key changes must be exactly the tasks that declare the
value (``@task(reads=...)``) and everything downstream of them; a value declared inert
(``schema(inert=...)``) changes no key; and every value is declared by some task or inert.
Together with :class:`pipeline.taskdef.Params` (a task reading an undeclared value fails),
this is the guarantee that a user's value reaches the computation and enters its key.
"""

from __future__ import annotations

import copy
import dataclasses
import shutil
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from pipeline.artifacts import InputError
from pipeline.config import register, stage_schemas
from pipeline.graph import GraphBuilder, PlanError, PlanIncomplete
from pipeline.runner import run_graph
from pipeline.store import Store
from tests.conftest import DATA, shared_cache
from tests.tasks.planning import other_value
from tests.test_array import E2E as ARRAY_E2E

pytestmark = pytest.mark.slow

# The built-in scene as the presets have it (24 views: fewer leave SfM without a model), one
# view held out; only the view selection is computed, the rest is planned.
SMALL_INDOOR = ["views.holdout=1"]
# a short novel path, so that the synthesis's novel_* values have tasks that read them
NOVEL = ["synthesize.novel_path=[view_000,view_002]", "synthesize.novel_frames=3"]
# Each option is planned inside a real graph that uses it.
BASES = {
    "indoor": ["+experiment=indoor", *SMALL_INDOOR, "stereo=sgbm"],
    "indoor_pmvs": ["+experiment=indoor_pmvs"],
    "indoor_dense": ["+experiment=indoor_dense"],
    "indoor_mvsnet": ["+experiment=indoor_dense", "densify=mvsnet"],
    "indoor_delaunay": ["+experiment=indoor", *SMALL_INDOOR, "mesh=delaunay"],
    "indoor_bpa": ["+experiment=indoor", *SMALL_INDOOR, "mesh=bpa"],
    "indoor_vertex": ["+experiment=indoor", *SMALL_INDOOR, "texture=vertex"],
    "temple": ["+experiment=temple", "dataset.limit=10", "views.holdout=1"],
    "temple_known": [
        "+experiment=temple",
        "dataset.limit=10",
        "views.holdout=1",
        "sfm=known_poses",
    ],
    "outdoor": [
        "+experiment=outdoor",
        "dataset.width=160",
        "dataset.height=120",
        "dataset.aperture_samples=4",
        "terrain.trials=2",
    ],
    "outdoor_dehaze": [
        "+experiment=outdoor",
        "dataset.width=160",
        "dataset.height=120",
        "dataset.aperture_samples=4",
        "terrain.trials=2",
        "enhance=dehaze",
    ],
    "outdoor_dof": [
        "+experiment=outdoor",
        "dataset.width=160",
        "dataset.height=120",
        "dataset.aperture_samples=4",
        "terrain.trials=2",
        "enhance=dof",
    ],
    "outdoor_refocus": [
        "+experiment=outdoor",
        "dataset.width=160",
        "dataset.height=120",
        "dataset.aperture_samples=4",
        "terrain.trials=2",
        "enhance=refocus",
    ],
    "indoor_dibr": ["+experiment=indoor", *SMALL_INDOOR, "synthesize=dibr", *NOVEL],
    "indoor_mpi": ["+experiment=indoor", *SMALL_INDOOR, "synthesize=mpi", *NOVEL],
    "redwood": ["+experiment=redwood_tsdf"],
    "indoor_tsdf": ["dataset=indoor", "~sfm", "fuse=tsdf"],
    # the moving scene's sequence, small; nothing computed
    "dynamic": ["dataset=dynamic", "~sfm", "dataset.width=160", "dataset.height=120"],
    # the next-frame prediction on it (the preset), small; the scene's metadata computed
    "dynamic_future": ["+experiment=dynamic", "dataset.width=160", "dataset.height=120"],
    "dynamic_future_dibr": [
        "+experiment=dynamic",
        "dataset.width=160",
        "dataset.height=120",
        "future=dibr",
    ],  # fmt: skip
    # relative depth aligned to the depth camera's samples; no SfM, nothing computed
    "indoor_depth_align": [
        "dataset=indoor",
        "~sfm",
        "depth_align=fit",
        "depth_align.relative=synthetic",
    ],
    # the camera array: the graph tests/test_array.py runs end to end
    "array": ARRAY_E2E,
    # the same with the adaptive choice of its views
    "array_select": [("views=array" if o == "views=default" else o) for o in ARRAY_E2E],
    # generated MVS training scenes alone (no dataset); nothing computed
    "mvsnet_data": ["+experiment=mvsnet_data"],
    # a generated scene as a dataset (the preset), small; its view selection computed
    "generated_dense": [
        "+experiment=generated_dense",
        "dataset.width=320",
        "dataset.height=240",
        "dataset.fx_range_px=[225.0,300.0]",
        "dataset.n_views=8",
        "dataset.texture_size=128",
    ],
    "middlebury": [
        "dataset=stereo",
        f"dataset.path={DATA / 'middlebury_stereo'}",
        "~sfm",
        "stereo=sgbm",
    ],
}
OPTION_BASE = {
    ("dataset", "indoor"): "indoor",
    ("dataset", "folder"): "temple",
    ("dataset", "rgbd"): "redwood",
    ("dataset", "stereo"): "middlebury",
    ("ingest", "default"): "indoor",
    ("sfm", "colmap"): "indoor",
    ("sfm", "known_poses"): "temple_known",
    ("views", "default"): "indoor",
    ("densify", "planesweep"): "indoor",
    ("densify", "pmvs"): "indoor_pmvs",
    ("densify", "mvsnet"): "indoor_mvsnet",
    ("stereo", "sgbm"): "indoor",
    ("depth_camera", "default"): "indoor",
    ("fuse", "depth"): "indoor_dense",
    ("fuse", "hybrid"): "indoor",
    ("fuse", "tsdf"): "indoor_tsdf",
    ("mesh", "poisson"): "indoor",
    ("mesh", "delaunay"): "indoor_delaunay",
    ("mesh", "bpa"): "indoor_bpa",
    ("measure", "default"): "indoor",
    ("texture", "mrf"): "indoor",
    ("texture", "vertex"): "indoor_vertex",
    ("evaluate", "heldout"): "indoor",
    ("dataset", "outdoor"): "outdoor",
    ("terrain", "dem"): "outdoor",
    ("enhance", "all"): "outdoor",
    ("enhance", "dehaze"): "outdoor_dehaze",
    ("enhance", "dof"): "outdoor_dof",
    ("enhance", "refocus"): "outdoor_refocus",
    ("synthesize", "dibr"): "indoor_dibr",
    ("synthesize", "mpi"): "indoor_mpi",
    ("dataset", "array"): "array",
    ("densify", "multibaseline"): "array",
    ("views", "array"): "array_select",
    ("dataset", "dynamic"): "dynamic",
    ("future", "mpi"): "dynamic_future",
    ("future", "dibr"): "dynamic_future_dibr",
    ("depth_align", "fit"): "indoor_depth_align",
    ("training_data", "mvsnet"): "mvsnet_data",
    ("dataset", "generated"): "generated_dense",
}
NEEDS_DATA = {
    "temple": "temple_ring",
    "temple_known": "temple_ring",
    "redwood": "redwood_rgbd5",
    "middlebury": "middlebury_stereo",
}
# Values whose change is not a plain +1 / x1.25 / not: another valid value of the option; a
# dict sets several values of the section together (values that are only valid as a set).
ALTERNATIVES = {
    "views.choice": "fixed",  # the base chooses adaptively
    "views.n": 7,  # a fixed pattern's count too
    "views.criterion": "worst",
    "views.coarse_depth": "subset",
    "views.roi": "none",  # the base (indoor) has the dataset's box: none drops it
    "evaluate.without_holdout": "skip",  # the base holds views out: skip changes nothing
    "dataset.extensions": [".png"],
    "dataset.calibration": None,
    "dataset.poses": None,
    "dataset.camera_mode": "per_image",
    "dataset.limit": 3,
    "dataset.cx": 300.0,
    "dataset.cy": 200.0,
    "dataset.color_dir": "color",
    "dataset.depth_dir": "depth_copy",  # the fixture's copy of the data has this folder too
    "dataset.intrinsics": {
        "intrinsics": None,
        "fx": 525.0,
        "fy": 525.0,
        "cx": 319.5,
        "cy": 239.5,
    },
    "dataset.fx": 500.0,
    "dataset.fy": 500.0,
    "dataset.trajectory": None,
    "dataset.trajectory_format": "log",
    "dataset.layout": "middlebury",
    "dataset.focal_px": 100.0,
    "dataset.baseline_m": 0.1,
    "dataset.pairs": ["tsukuba"],
    "ingest.max_size": 320,
    "sfm.method": "sequential",
    "sfm.camera_model": "PINHOLE",
    "sfm.refine_intrinsics": True,
    "views.subset": 20,
    "densify.num_sources": 3,
    "densify.num_depths": 48,  # densify=mvsnet needs a multiple of 4
    "densify.fine_planes": 32,  # densify=mvsnet: a multiple of 4 (the default 0 is off)
    "densify.patch_size": 7,
    "evaluate.ssim_window": 9,
    "views.holdout": 2,
    "densify.propagation_distances": [1, 4],
    "depth_camera.registration": "sfm",
    "stereo.depth_range_m": [0.3, 3.0],
    "stereo.mode": "sgbm",
    "fuse.method": "colmap",
    "fuse.voxel_size": 0.002,
    "fuse.use_depth_camera": "true",
    "fuse.use_stereo": "true",
    "mesh.source": "densify",
    "mesh.trim_spacing": "local",
    "mesh.orient_normals": "keep",
    "measure.plane_dist": 0.005,
    "measure.base": "flat",
    "measure.known_distance": {"a": [0, 0, 0], "b": [1, 0, 0], "metres": 0.5},
    "measure.known_object": {"name_or_index": 0, "dimension": "length", "metres": 0.3},
    "texture.empty_color": [0, 0, 0],
    "sfm.given_poses": "align",
    "dataset.airlight": [0.7, 0.75, 0.8],
    "enhance.beta": "far",
    "enhance.refocus_m": 20.0,
    "synthesize.depth": "ground_truth",
    "synthesize.ssim_window": 9,
    "synthesize.novel_path": ["view_001", {"view": "view_003", "offset": [0.0, 0.0, 0.05]}],
    "synthesize.without_holdout": "skip",  # the base holds views out: skip changes nothing
    "dataset.heldout_between": [[0.5, 0.5], [3.5, 3.5]],
    "dataset.heldout_outside": [[2.0, 5.0], [5.0, 2.0]],
    "densify.occlusion": "sides",
    "densify.subpixel": "parabola",
    # relative=onnx plans with any existing file as the model (planning only hashes it)
    "depth_align.relative": {"relative": "onnx", "model": __file__},
    "depth_align.metric": "depth_camera",  # the base's auto resolves to it: only keys change
    "depth_align.output": "depth",
    "depth_align.input_width": 64,
    "depth_align.input_height": 48,
    "depth_align.max_depth_m": 5.0,
    "future.depth": "depth_camera",
    "future.ssim_window": 9,
    "future.extrapolation": "twist",
    "future.flow_preset": "fast",
    # fewer scenes (inert: the remaining scenes and the contact sheet of the first 8 keep
    # their keys; more would add tasks)
    "training_data.n_scenes": 40,
    "training_data.texture_size": 256,  # a power of two
    "dataset.texture_size": 256,  # a power of two (dataset=generated checks it when planning)
}
TOGETHER = {"dataset.intrinsics", "depth_align.relative"}
# Not a key ingredient by design: the data folder (its files' contents are; moving it keeps
# every key, tests/test_e2e_data.py) and the planner's name; depth_align's model file and
# folder of relative maps and densify=mvsnet's weights folder likewise (their files' contents
# are in the keys).
NOT_KEYED = {"impl", "path", "dem_file", "ortho_file", "model", "relative_dir", "weights"}


def _compose(overrides: list[str]) -> dict:
    cfg = compose(config_name="config", overrides=overrides)
    return OmegaConf.to_container(cfg, resolve=True)


def _data_params(node) -> dict:
    """The parameters a planner handed ``node`` besides its declared config values."""
    declared = {q.rsplit(".", 1)[-1] for q in node.reads} | set(node.reads)
    return {k: v for k, v in node.params.items() if k not in declared}


def _descendants(g: GraphBuilder, labels: set[str]) -> set[str]:
    children: dict[str, set[str]] = {}
    for node in g.nodes.values():
        for up in node.upstream():
            children.setdefault(up.label, set()).add(node.label)
    out, stack = set(labels), list(labels)
    while stack:
        for child in children.get(stack.pop(), ()):
            if child not in out:
                out.add(child)
                stack.append(child)
    return out


def _plan(config: dict, store: Store, compute: bool) -> GraphBuilder:
    holder = {}

    def executor(nodes):
        return run_graph(holder["g"], store, config["cluster"], nodes)

    g = GraphBuilder(config=config, executor=executor if compute else None, store=store)
    holder["g"] = g
    try:
        g.plan_all()
    except PlanIncomplete:
        pass  # dry run: planning stops where a result the plan depends on is not cached
    return g


@pytest.fixture(scope="module")
def hydra_ctx():
    register()
    with initialize_config_module(config_module="conf", version_base="1.3"):
        yield


@pytest.fixture(scope="module")
def planned(hydra_ctx, tmp_path_factory):
    """base name -> (config, store, base graph); each base planned (and its selection
    computed) once."""
    cache = {}

    def get(base: str):
        if base not in cache:
            if base in NEEDS_DATA and not (DATA / NEEDS_DATA[base]).is_dir():
                pytest.skip(f"{DATA / NEEDS_DATA[base]} not present")
            config = _compose(BASES[base])
            if base == "redwood":  # a copy with a second depth folder, for dataset.depth_dir
                data = tmp_path_factory.getbasetemp() / "redwood_rgbd5"
                if not data.exists():
                    shutil.copytree(DATA / "redwood_rgbd5", data)
                    shutil.copytree(data / "depth", data / "depth_copy")
                config["dataset"]["path"] = str(data)
            # the e2e modules' shared cache: their SfM of the built-in scene is this one's
            config["cache"]["root"] = str(shared_cache(tmp_path_factory))
            store = Store(config["cache"]["root"])
            cache[base] = (config, store, _plan(config, store, compute=True))
        return cache[base]

    return get


@pytest.mark.parametrize(("group", "option"), sorted(OPTION_BASE))
def test_each_value_changes_exactly_the_keys_of_the_tasks_that_declare_it(planned, group, option):
    schema = stage_schemas()[(group, option)]
    config, store, g0 = planned(OPTION_BASE[(group, option)])
    assert config[group]["impl"] == dataclasses.fields(schema)[0].default, "wrong base"
    base_keys = {n.label: n.key for n in g0.nodes.values()}
    base_inputs = {n.label: sorted(u.label for u in n.upstream()) for n in g0.nodes.values()}
    base_data = {n.label: _data_params(n) for n in g0.nodes.values()}
    declared = {q for n in g0.nodes.values() for q in n.reads}
    inert = set(getattr(schema, "__inert__", ()))
    problems = []
    for f in dataclasses.fields(schema):
        if f.name in NOT_KEYED:
            continue
        q = f"{group}.{f.name}"
        if f.name not in inert and q not in declared:
            problems.append(f"{q}: no task declares it and it is not inert")
            continue
        altered = copy.deepcopy(config)
        new = other_value(q, config[group][f.name], ALTERNATIVES)
        together = new if q in TOGETHER else {f.name: new}
        altered[group].update(together)
        try:
            g1 = _plan(altered, store, compute=False)
        except (PlanError, InputError) as exc:
            problems.append(f"{q}={new!r} refused while planning: {exc}")
            continue
        changed = {n.label for n in g1.nodes.values() if base_keys.get(n.label) != n.key}
        qs = {f"{group}.{k}" for k in together}
        declaring = {n.label for n in g1.nodes.values() if qs & set(n.reads)}
        # A value that chooses which views exist (dataset.limit) reshapes the graph: a task
        # whose set of inputs changed changes key too, as does what depends on it.
        reshaped = {
            n.label
            for n in g1.nodes.values()
            if n.label in base_inputs
            and sorted(u.label for u in n.upstream()) != base_inputs[n.label]
        }
        # A value that changes what a planner hands a task as data (the folder dataset's given
        # calibration decides whether ingest applies the EXIF orientation) changes that
        # task's key too: its data parameters are in the key, in plain sight.
        replanned = {
            n.label
            for n in g1.nodes.values()
            if n.label in base_data and _data_params(n) != base_data[n.label]
        }
        expected = set() if f.name in inert else _descendants(g1, declaring | reshaped | replanned)
        if f.name not in inert and not declaring:
            problems.append(f"{q}: no task of the altered plan declares it")
        elif changed != expected:
            problems.append(
                f"{q}: keys changed {sorted(changed - expected)[:5]} beyond the declaring "
                f"tasks and theirs; expected but unchanged {sorted(expected - changed)[:5]}"
            )
    assert not problems, "\n".join(problems)


def test_every_option_is_covered():
    assert set(stage_schemas()) == set(OPTION_BASE)


def test_bases_exist():
    conf = Path(__file__).resolve().parents[1] / "conf" / "experiment"
    for overrides in BASES.values():
        for o in overrides:
            if o.startswith("+experiment="):
                assert (conf / f"{o.split('=', 1)[1]}.yaml").is_file(), o
