"""Parameters of the mesh stage (specimen.yaml section ``mesh``).  Light module: pydantic only."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from kneeprep.structures import CARTILAGES, MENISCI

#: Anatomical axes (rows: anterior, superior, subject's right) in common frames.
FRAME_AXES = {
    "LPS": [[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]],
    "RAS": [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
    # OpenSim: +x anterior, +y superior, +z to the subject's right (lateral of a right knee)
    "opensim": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
}


class MeshParams(BaseModel):
    """How hex templates are morphed onto the specimen's cartilage and meniscus surfaces."""
    model_config = ConfigDict(extra="forbid")

    structures: list[str] = Field(default_factory=lambda: list(CARTILAGES + MENISCI),
                                  description="Structures to mesh (kneeprep.structures names).")
    side: Literal["right", "left"] = Field("right", description="Knee side; templates are right "
                                           "knees and are mirrored for a left knee.")
    frame: Literal["LPS", "RAS", "opensim", "none"] = Field(
        "LPS", description="Frame of the surfaces, giving the anatomical directions used to orient "
        "the templates; 'none' = orient by principal axes only (no orientation check).")
    axes: list[list[float]] | None = Field(None, description="Explicit anatomical axes (3x3 rows: "
                                           "anterior, superior, subject's right) in the surface "
                                           "frame; overrides 'frame'.")
    templates_dir: str | None = Field(None, description="Folder of template .vtu/.json files "
                                      "(default: the project's templates/).")
    workers: int = Field(0, ge=0, description="Processes that mesh the structures in parallel "
                         "(each structure is meshed independently; the meshes are the same for "
                         "any value).  0 = automatic: the CPUs this process may use, at most one "
                         "per structure, or the environment variable KNEEPREP_MESH_WORKERS when "
                         "set (the Snakemake rule passes its threads); 1 = one after the other.")
    icp_iterations: int = Field(30, ge=1, description="Rigid + affine ICP iterations.")
    nonrigid_iterations: int = Field(10, ge=0, description="Iterated Gaussian-RBF registration "
                                     "steps (kernel width shrinks geometrically).")
    sigma_start: float = Field(0.25, gt=0, description="First RBF kernel width as a fraction of "
                               "the template's bounding-box diagonal.")
    sigma_end: float = Field(2.5, gt=0, description="Last RBF kernel width in element sizes.")
    rbf_regularization: float = Field(0.05, ge=0, description="Ridge weight of the RBF fit "
                                      "(relative to the kernel's diagonal).")
    method: Literal["auto", "columns", "project"] = Field(
        "auto", description="Fit onto the target: 'columns' (top face slid on the target, "
        "columns dropped to the bottom face; cartilage), 'project' (boundary nodes moved onto "
        "their target parts in guarded steps; menisci); 'auto' picks by template kind.")
    sheet_placement: Literal["auto", "disk_map", "slide"] = Field(
        "auto", description="How the articular face of a template goes onto an OPEN "
        "articular sheet: 'disk_map' (sheet and template face mapped to the unit disk by "
        "harmonic maps with matched boundaries; each node takes the sheet point at its disk "
        "position), 'slide' (projected and smoothed on the sheet, rim on the sheet boundary); "
        "'auto' = disk_map for the femoral sheet template, slide for the plates.")
    smooth_iterations: int = Field(40, ge=0, description="Quality-guarded smoothing sweeps with "
                                   "boundary nodes sliding on the target.")
    untangle_iterations: int = Field(40, ge=0, description="Largest number of untangling sweeps "
                                     "(Knupp-style penalty on corner Jacobians below beta) run "
                                     "after the fit, before the smoothing.")
    untangle_beta: float = Field(0.05, gt=0, lt=1, description="Untangling target beta of each "
                                 "corner Jacobian as a fraction of the product of the element's "
                                 "mean edge lengths (0.05 ~ scaled Jacobian 0.05).")
    optimize_iterations: int = Field(12, ge=0, description="Sweeps of local quality optimisation "
                                     "(trial moves of the nodes of poor elements).")
    face_fit_iterations: int = Field(3, ge=0, description="Last step: sweeps of least-squares "
                                     "fitting of the bilinear boundary faces to the target (nodes "
                                     "move along their normals so the faces straddle a curved "
                                     "target instead of cutting chords inside it); 0 = nodes stay "
                                     "exactly on the target.")
    max_fit_iterations: int = Field(6, ge=0, description="After the face fit: sweeps of a "
                                    "node-by-node search that lowers the largest mesh-to-target "
                                    "distance where a boundary sample is farther than 0.8 x "
                                    "max_max_distance (target features narrower than an "
                                    "element: rounded edges, label-map steps, a rim lip); moves "
                                    "keep every element's quality guard; skipped when the mesh "
                                    "is more than 2 x max_max_distance off somewhere; 0 = off.")
    quality_fit_iterations: int = Field(4, ge=0, description="After the face fit, before the "
                                        "worst-sample refinement: sweeps of a node-by-node search "
                                        "that raises the scaled Jacobian of the elements below 0.5; "
                                        "boundary nodes may leave the target as long as each of "
                                        "their faces stays within quality_fit_distance of it (where "
                                        "the target's shape caps a corner angle, e.g. a rounded "
                                        "edge between two target parts); no element drops below "
                                        "min(its value, 0.5), no AR above max(its value, "
                                        "max_aspect_ratio); skipped when the mesh is more than 2 "
                                        "x max_max_distance off somewhere; 0 = off.")
    quality_fit_distance: float = Field(0.4, ge=0, description="mm; the largest face-to-target "
                                        "distance (5 x 5 samples per face) the quality search may "
                                        "leave a face at (a face already farther may not get "
                                        "farther).")
    restarts: int = Field(2, ge=0, description="When a structure's mesh misses a target, the "
                          "morph is run again from the template with every node jittered by "
                          "restart_jitter (seeds 1, 2, ...), at most this many times, stopping "
                          "at the first mesh that meets every target; the mesh with the fewest "
                          "unmet targets is kept (ties: the earlier) and the report's "
                          "'restarts' lists every run.  0 = off.")
    restart_jitter: float = Field(1e-3, gt=0, description="mm; standard deviation of the "
                                  "Gaussian jitter of the template's nodes in a restart.")
    optimize_target: float = Field(0.55, description="Elements below this scaled Jacobian get "
                                   "their nodes optimised.")
    max_rotation_deg: float = Field(45.0, gt=0, description="Largest rotation [deg] the alignment "
                                    "may make away from the anatomical orientation before the "
                                    "template is declared unalignable.")
    check_side: bool = Field(True, description="Also fit the mirrored template and refuse the "
                             "morph when the mirror fits much better (wrong knee side).")
    max_fit_rms: float = Field(0.12, gt=0, description="Largest RMS alignment residual, as a "
                               "fraction of the target's size, before the fit is declared bad.")
    scale_range: tuple[float, float] = Field((0.3, 3.0), description="Allowed template->target "
                                             "scale factors (singular values of the affine map).")
    bone_distance: float = Field(0.8, gt=0, description="Target faces closer than this [mm] to "
                                 "the underlying bone (and facing it) form the deep face.")
    rim_thickness: float = Field(0.6, ge=0, description="Cartilage/meniscus rim: where the target "
                                 "is thinner than this [mm] the sliver is left out of the mesh so "
                                 "rim elements keep a usable height (reported as volume and "
                                 "target-to-mesh distance).")
    meniscus_rim_height: float = Field(0.6, ge=0, description="Menisci: after the projection "
                                       "onto the target the inner-rim nodes slide on the mesh's "
                                       "own inner face (no longer on the target's inner-rim "
                                       "part, the jagged sliver at the thin wedge tip, on which "
                                       "the later steps bunched them at one end of their "
                                       "column), and where the inner-rim "
                                       "column is lower than this [mm] each cross-section's "
                                       "radial columns are first re-spaced so the inner rim "
                                       "sits where the mesh is this high (at most one column "
                                       "in); a tip left outside counts as volume error.  0 = "
                                       "off (the inner rim follows the target's inner-rim part; "
                                       "kneeprep.geometry.meniscus_rim, docs/meshing.md).")
    meniscus_horn_stations: int = Field(8, ge=0, description="Menisci: after the projection "
                                        "the last this many stations of the posterior horn are "
                                        "laid out again inside the projected mesh, tried only "
                                        "where at least meniscus_horn_min_poor of them are below "
                                        "scaled Jacobian 0.5 and kept only where that removes at "
                                        "least meniscus_horn_min_gain of them and inverts none "
                                        "(horns bent out of shape by the registration: "
                                        "lenhart2015; the pyMSKT and sample menisci are left as "
                                        "they are).  How (meniscus_horn_cap_mode 'auto'): a "
                                        "fanned horn (inner rim much shorter than the periphery, "
                                        "the cap lying along the horn's side) gets a cap across "
                                        "its tip, a little short of it (the tip beyond is left "
                                        "out; the cap nodes slide on the mesh's own cap); "
                                        "another horn keeps its cap and has its last "
                                        "meniscus_horn_keep_stations stations spaced evenly "
                                        "along the inner rim and the periphery.  0 = off "
                                        "(session 5 behaviour; kneeprep.geometry.meniscus_horn, "
                                        "docs/meshing.md, sessions 5 and 6).")
    meniscus_horn_stations_anterior: int = Field(10, ge=0, description="Menisci: as "
                                                 "meniscus_horn_stations, for the anterior "
                                                 "horn (0 = off).")
    meniscus_horn_keep_stations: int = Field(16, ge=0, description="Menisci: stations "
                                             "re-spaced at a horn that is not fanned (its cap "
                                             "kept; cap_mode 'auto'); 0 = as many as "
                                             "meniscus_horn_stations(_anterior).")
    meniscus_horn_cap: float = Field(0.3, gt=0, le=2, description="Menisci: depth of the "
                                     "horn tip left out, as a fraction of half the width of "
                                     "the last kept station (cap_mode 'axis' and a fanned horn "
                                     "under 'auto'; 'path': the cap's length along the horn's "
                                     "outline as a fraction of the width).")
    meniscus_horn_cap_mode: Literal["auto", "axis", "path", "keep"] = Field(
        "auto", description="Menisci: 'auto': 'axis' for a horn fanned out by the registration "
        "(its old inner rim shorter than kneeprep.geometry.meniscus_horn.FAN_RATIO x its old "
        "periphery over the re-placed stations), else 'keep'; 'axis': the cap across the horn "
        "axis, a little short of the tip; 'path': the cap centred on the tip along the horn's "
        "outline; 'keep': the old cap, the stations only spaced evenly along the inner rim and "
        "the periphery.")
    meniscus_horn_upright: int = Field(3, ge=0, description="Menisci: the re-placed horn "
                                       "stations' columns are set upright along the horn "
                                       "(the registration leaves them leaning 40-60 deg on "
                                       "lenhart2015), fully from this many stations past the "
                                       "kept one on; 0 = as sampled (also the fallback where "
                                       "upright columns would invert an element).")
    meniscus_horn_min_poor: float = Field(0.15, ge=0, le=1, description="Menisci: a horn is "
                                          "re-placed only where at least this fraction of its "
                                          "re-placed stations' elements are below scaled "
                                          "Jacobian 0.5 after the projection (lenhart2015: "
                                          "posterior 54 / 69 %, medial anterior 18 %; pyMSKT and "
                                          "the sample 0-11 %, the sample's medial anterior horn "
                                          "18 %, which the gain guard keeps as it is).")
    meniscus_horn_min_gain: float = Field(0.1, ge=0, le=1, description="Menisci: a horn "
                                          "re-placement is kept only if it removes at least this "
                                          "fraction of the horn's elements below scaled Jacobian "
                                          "0.5 (and inverts none).")
    repair: bool = Field(True, description="Repair small holes / flipped normals of targets (with "
                         "a warning in the report) instead of raising MeshError.")
    close_tunnels: bool = Field(False, description="Closed plate targets (tibial, patellar "
                                "cartilage) with tunnels through the plate (genus > 0, label-map "
                                "artefacts) are repaired before the morph: each tunnel is plugged "
                                "at the plate's own top and bottom levels (kneeprep.geometry."
                                "repair), with a warning and 'target_repair' in the report (genus, "
                                "volume and area added, figures against the original surface); a "
                                "target that cannot be repaired raises MeshError.  False = the "
                                "mesh follows the tunnels.")
    tunnel_strict: bool = Field(False, description="Raise MeshError when a plate target keeps "
                                "handles after the tunnel repair (handles that do not run through "
                                "the thickness, or narrower than tunnel_voxel); False = mesh it "
                                "with them and say so in a warning.")
    tunnel_voxel: float = Field(0.3, gt=0, description="Grid spacing [mm] of the tunnel repair "
                                "(columns cast through the plate, plug surfaces).")
    tunnel_min_area: float = Field(2.0, ge=0, description="Only tunnels whose cross-section "
                                   "through the plate is at least this [mm^2] are plugged; "
                                   "smaller ones are left (the morph caps the small holes of a "
                                   "plate target for the fit).")
    tunnel_margin: float = Field(1.0, ge=0, description="How far [mm] a tunnel's plug reaches "
                                 "past its edge into the full-thickness plate.")
    tunnel_bay_width: float = Field(0.0, ge=0, description="close_tunnels: also fill the bays "
                                    "of the plate's outline (cracks, notches running in from "
                                    "the rim) narrower than this [mm], plugged like the tunnels "
                                    "(kneeprep.geometry.repair); 0 = none.")
    rim_follow: Literal["auto", "always", "never"] = Field(
        "auto", description="Closed plate targets: the articular rim nodes are placed on a clean "
        "rim curve (the articular/side boundary's longest closed walk, necks narrower than "
        "rim_neck cut, zigzag smoothed over rim_sigma) by an order-keeping arc-length "
        "correspondence (kneeprep.geometry.rimline) instead of closest-point sliding along the "
        "raw rim line, so they reach the rim's lobes; 'auto' = only when every hole of the "
        "articular and deep faces is capped (a target whose tunnels the mesh follows got "
        "inverted elements with it), 'always', 'never'.  'rim_line' in the report gives the "
        "rim line left more than 2 mm from every rim node (docs/meshing.md).")
    rim_follow_deep: bool = Field(False, description="rim_follow: the deep rim nodes follow the "
                                  "deep rim curve the same way (off: measured worse; they slide "
                                  "on the raw deep rim line).")
    rim_neck: float = Field(1.0, ge=0, description="rim_follow: where the rim curve comes back "
                            "within this distance [mm] of itself after more than 3 x as much "
                            "arc (a crack, a pinched hole, a lobe narrower than this), the "
                            "detour is cut off; 0 = no cut.")
    rim_sigma: float = Field(0.5, ge=0, description="rim_follow: Gaussian smoothing width [mm of "
                             "arc] of the rim curve (the label zigzag); 0 = none.")
    rim_even: int = Field(20, ge=0, description="rim_follow: sweeps of 1-D diffusion of the rim "
                          "nodes' arc-length parameters toward even spacing along the curve "
                          "(0 = order-keeping correspondence only).")
    open_plate_relax: bool = Field(True, description="Tibial / patellar plates on an OPEN "
                                   "articular sheet: the articular face is laid out again on the "
                                   "sheet (kneeprep.geometry.plate_relax): rim nodes placed by arc "
                                   "length on the trimmed sheet's clean rim curve, interior nodes "
                                   "by a harmonic map with the template's mean value weights in "
                                   "the sheet's mean plane, lifted onto the sheet; then the "
                                   "columns are rebuilt.  False = closest-point sliding.")
    open_plate_neck: float = Field(2.0, ge=0, description="open_plate_relax: necks of the rim "
                                   "curve narrower than this [mm] are cut (a narrow bay of the "
                                   "trimmed sheet is bridged); 0 = none.")
    open_plate_sigma: float = Field(0.5, ge=0, description="open_plate_relax: Gaussian smoothing "
                                    "width [mm of arc] of the rim curve.")
    open_plate_even: int = Field(20, ge=0, description="open_plate_relax: sweeps of arc-length "
                                 "evening of the rim nodes along the rim curve.")
    open_plate_rim_cell: float = Field(1.0, gt=0, le=1, description="open_plate_relax: width "
                                       "of the rim cells across the rim in the reference layout "
                                       "of the harmonic map, as a fraction of the template's.")
    open_plate_metric: int = Field(3, ge=0, description="open_plate_relax: rounds of re-weighting "
                                   "the plane map's edges by their squared plane-to-sheet stretch "
                                   "(edges even on the sheet rather than in the plane); 0 = none.")
    open_plate_trim_factor: float = Field(0.0, ge=0, description="open_plate_relax: the rim "
                                          "sliver is cut at the thickness k x layers x rim "
                                          "spacing / max_aspect_ratio (k = this factor) when that "
                                          "is below rim_thickness (less volume left out); 0 = "
                                          "at rim_thickness.")
    open_plate_template: bool = Field(True, description="Plates on an OPEN articular sheet use "
                                      "the template '<structure>_open' of the templates folder "
                                      "when there is one (templates/: medial and lateral tibial "
                                      "cartilage, a finer O-grid: 96 rim cells instead of 72, "
                                      "so the rim sliver can be trimmed thinner at the same "
                                      "aspect ratio; docs/meshing.md); closed targets always "
                                      "use the "
                                      "structure's own template.  False = the own template "
                                      "everywhere.")
    open_template_trim_factor: float = Field(1.5, ge=0, description="open_plate_template: "
                                             "open_plate_trim_factor used with the open-sheet "
                                             "template (rim sliver cut at k x layers x rim "
                                             "spacing / max_aspect_ratio when thinner than "
                                             "rim_thickness).")
    open_template_rim_cell: float = Field(0.6, gt=0, le=1, description="open_plate_template: "
                                          "open_plate_rim_cell used with the open-sheet "
                                          "template (width of the rim cells across the rim in "
                                          "the reference layout, fraction of the template's).")
    open_template_even: int = Field(1000, ge=0, description="open_plate_template: "
                                    "open_plate_even used with the open-sheet template (sweeps "
                                    "of arc-length evening of the rim nodes; 1000 = nearly even "
                                    "rim spacing, so the layout does not follow which rim nodes "
                                    "the correspondence anchored: 1e-3 mm vertex noise moved the "
                                    "lenhart2015 medial tibial volume by 0.4 points with 20).")
    closed_plate_relax: Literal["off", "articular", "deep", "both"] = Field(
        "off", description="CLOSED plate targets: the articular and / or deep face cut out of the "
        "target by its face labels is laid out again like an open sheet (kneeprep.geometry."
        "closed_relax, with the open_plate_* options) instead of sliding; 'off' (measured, no "
        "target gained: docs/meshing.md, session 6 closed patellar cartilage).")
    closed_sheet_relayout: bool = Field(True, description="Femoral cartilage on a CLOSED "
                                        "target: the articular face is laid out on the target's "
                                        "articular part cut out as a sheet, by the disk map of the "
                                        "open femoral sheet (kneeprep.geometry.closed_femoral), "
                                        "instead of closest-point sliding.  False = sliding.")
    closed_patellar_relayout: bool = Field(True, description="Patellar cartilage on a CLOSED "
                                           "target (kneeprep.geometry.closed_patellar): tunnels "
                                           "and bays narrower than closed_patellar_bay_width "
                                           "plugged (as close_tunnels), the rim sliver at "
                                           "closed_patellar_rim_thickness, both faces laid out "
                                           "on the cut-out parts by the closed femoral disk map, "
                                           "rim columns' inner nodes on the side wall; distances "
                                           "and volume then against the plugged target (the "
                                           "report's target_repair has the original's).  On "
                                           "since session 11; False = the sliding fit "
                                           "(docs/meshing.md, sessions 7 and 11).")
    closed_patellar_bay_width: float = Field(5.0, ge=0, description="closed_patellar_relayout: "
                                             "tunnel_bay_width [mm] used on that path.")
    closed_patellar_rim_thickness: float = Field(0.5, ge=0, description="closed_patellar_"
                                                 "relayout: rim_thickness [mm] used on that path.")
    min_scaled_jacobian: float = Field(0.3, description="Quality target: min scaled Jacobian.")
    scaled_jacobian_p1: float = Field(0.5, description="Quality target: scaled Jacobian of 99 % "
                                      "of the elements.")
    max_aspect_ratio: float = Field(10.0, description="Quality target: max aspect ratio.")
    max_mean_distance: float = Field(0.1, description="Target [mm]: mean boundary-to-target "
                                     "distance.")
    max_max_distance: float = Field(0.5, description="Target [mm]: max boundary-to-target distance.")
    max_volume_error: float = Field(0.02, description="Target: relative volume error.")
