"""``gsvisloc dataset 7scenes|cambridge|scannetpp``: the paper's benchmarks as gsvisloc scene folders."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import DebugOpt, JsonOpt, OverwriteOpt, QuietOpt, app, guarded

dataset_app = typer.Typer(help="Turn a downloaded benchmark scene into a gsvisloc scene folder: images/, "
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
            err.print(f"  note: {n}")
        err.print(f"  next: {s['next']}")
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
