"""``gsvisloc dataset 7scenes|cambridge|scannetpp|inria|splatfacto``: the paper's benchmarks and 3DGS training
outputs as gsvisloc scene folders."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import DebugOpt, JsonOpt, OverwriteOpt, QuietOpt, app, guarded

dataset_app = typer.Typer(help="Turn a downloaded benchmark scene, or a 3DGS training output (INRIA, "
                               "nerfstudio splatfacto), into a gsvisloc scene folder: images/, "
                               "sparse/0 (train, the input of 3DGS training), sparse_test/0, "
                               "queries_with_intrinsics.txt, gt_{train,test}.txt.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")

OutOpt = typer.Option(..., "--output", "-o", help="Scene folder to write.")
CopyOpt = typer.Option(False, "--copy-images", help="Copy the images instead of linking them.")


def _write(adapted, output: Path, copy_images: bool, overwrite: bool, json_out: bool, quiet: bool) -> None:
    from stages.datasets import write_layout

    from .console import err, print_json, progress_bar

    with progress_bar("writing images", enabled=not quiet) as update:
        s = write_layout(adapted, output, copy_images=copy_images, overwrite=overwrite, progress=update)
    if not quiet:
        err.print(f"{output}: {s['dataset']} {s['scene']}: {s['train_views']} train + {s['test_views']} test "
                  f"views, {s['init_points']:,} initial points")
        for n in s["notes"]:
            err.print(f"  note: {n}", soft_wrap=True)
        err.print(f"  next: {s['next']}", soft_wrap=True)
    if json_out:
        print_json(s)


@dataset_app.command("7scenes")
@guarded("dataset 7scenes")
def sevenscenes_cmd(
    scene_dir: Path = typer.Argument(..., metavar="SCENE_DIR", help="One scene as downloaded (TrainSplit.txt, "
                                                                    "TestSplit.txt, seq-XX/)."),
    output: Path = OutOpt,
    pgt: Optional[Path] = typer.Option(None, "--pgt", help="Folder of the SfM pseudo ground truth "
                                                          "({scene}_train.txt, {scene}_test.txt)."),
    init_points: int = typer.Option(100_000, help="Depth pixels back-projected as the initial cloud (0: none)."),
    copy_images: bool = CopyOpt, overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt,
    debug: bool = DebugOpt,
):
    """Microsoft 7-Scenes (original poses, or the SfM pseudo ground truth with --pgt)."""
    from stages.datasets import read_7scenes

    _write(read_7scenes(scene_dir, pgt, init_points), output, copy_images, overwrite, json_out, quiet)


@dataset_app.command("cambridge")
@guarded("dataset cambridge")
def cambridge_cmd(
    scene_dir: Path = typer.Argument(..., metavar="SCENE_DIR", help="The scene's images as downloaded "
                                                                    "(seqN/frameNNNNN.png, dataset_*.txt)."),
    output: Path = OutOpt,
    hloc_models: Optional[Path] = typer.Option(None, "--hloc-models", help="hloc's "
                                               "CambridgeLandmarks_Colmap_Retriangulated_1024px/{scene} folder "
                                               "(empty_all, model_train, list_query.txt); without it the "
                                               "original dataset_*.txt + reconstruction.nvm are read."),
    copy_images: bool = CopyOpt, overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt,
    debug: bool = DebugOpt,
):
    """Cambridge Landmarks (hloc's COLMAP models, or the original split files and NVM)."""
    from stages.datasets import read_cambridge_hloc, read_cambridge_original

    a = read_cambridge_hloc(scene_dir, hloc_models) if hloc_models else read_cambridge_original(scene_dir)
    _write(a, output, copy_images, overwrite, json_out, quiet)


@dataset_app.command("scannetpp")
@guarded("dataset scannetpp")
def scannetpp_cmd(
    scene_dir: Path = typer.Argument(..., metavar="SCENE_DIR", help="One ScanNet++ scene (with dslr/)."),
    output: Path = OutOpt,
    undistort: bool = typer.Option(True, "--undistort/--keep-fisheye", help="Undistort the fisheye DSLR "
                                   "images to PINHOLE as the ScanNet++ toolkit does (default), or keep "
                                   "OPENCV_FISHEYE cameras."),
    image_folder: str = typer.Option("resized_images", help="Image folder under dslr/."),
    copy_images: bool = CopyOpt, overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt,
    debug: bool = DebugOpt,
):
    """ScanNet++ DSLR (nerfstudio transforms.json, train/test lists)."""
    from stages.datasets import read_scannetpp

    _write(read_scannetpp(scene_dir, undistort, image_folder), output, copy_images, overwrite, json_out, quiet)


@dataset_app.command("inria")
@guarded("dataset inria")
def inria_cmd(
    out_dir: Path = typer.Argument(..., metavar="OUT", help="An INRIA 3DGS training output (--model_path: "
                                                            "point_cloud/iteration_N/, cameras.json, cfg_args)."),
    output: Path = OutOpt,
    source: Optional[Path] = typer.Option(None, "--source", help="The COLMAP folder it trained on (default: "
                                                                 "cfg_args' source_path)."),
    images: Optional[str] = typer.Option(None, "--images", help="Its image folder under the source (default: "
                                                                "cfg_args' images, else 'images')."),
    copy_images: bool = CopyOpt, overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt,
    debug: bool = DebugOpt,
):
    """INRIA 3DGS training output: its latest PLY as scene.ply, its cameras (sparse/0's where the source has
    one), every 8th view held out as INRIA's --eval does. `gsvisloc train --scenes OUT` reads OUT directly too."""
    from stages.datasets.inria import read_inria

    _write(read_inria(out_dir, source, images), output, copy_images, overwrite, json_out, quiet)


@dataset_app.command("splatfacto")
@guarded("dataset splatfacto")
def splatfacto_cmd(
    run_dir: Path = typer.Argument(..., metavar="RUN", help="The nerfstudio run folder (holds "
                                                            "dataparser_transforms.json), or that file."),
    ply: Path = typer.Option(..., "--ply", help="The PLY written by `ns-export gaussian-splat`."),
    data: Path = typer.Option(..., "--data", help="The data folder it trained on (transforms.json, images)."),
    output: Path = OutOpt,
    copy_images: bool = CopyOpt, overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt,
    debug: bool = DebugOpt,
):
    """nerfstudio splatfacto: the exported PLY as scene.ply and the cameras of transforms.json moved into its
    frame (nerfstudio's dataparser frame, scaled: see dataset.json's units_per_source_unit)."""
    from stages.datasets.splatfacto import read_splatfacto

    _write(read_splatfacto(ply, data, run_dir), output, copy_images, overwrite, json_out, quiet)
