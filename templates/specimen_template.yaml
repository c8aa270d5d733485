# kneeprep specimen file — every key, its meaning and its default.
# Generated from the schema by `python -m kneeprep.specimen_doc`; do not edit by hand.
# Relative paths resolve against this file's folder. Units: mm, N, s, MPa.

# Schema version of this file.
schema_version: 1

specimen:
  # Specimen identifier (used in paths).
  id: "knee01"

  # Which knee.
  side: "right"

  description: ""

images:
  # CT volume (bone). Defines the specimen frame.
  ct:
    # DICOM folder, NIfTI (.nii/.nii.gz), NRRD (.nrrd/.nhdr) or MHA/MHD file.
    path: "ct/"

    # DICOM SeriesInstanceUID to pick when the folder holds several series.
    series_uid: null

  # MR volume (cartilage, menisci); registered rigidly to the CT.
  mr:
    # DICOM folder, NIfTI (.nii/.nii.gz), NRRD (.nrrd/.nhdr) or MHA/MHD file.
    path: "mr.nii.gz"

    # DICOM SeriesInstanceUID to pick when the folder holds several series.
    series_uid: null

# MR->CT rigid registration (Mattes mutual information, multi-resolution).
registration:
  # Initial alignment: 'geometry' moves the MR image centre onto the CT image centre, 'moments'
  # matches intensity centres of mass, 'none' trusts the scanner coordinates (rotation centre
  # still at the CT centre).
  init: "geometry"

  # Mattes mutual information histogram bins.
  histogram_bins: 50

  # Fraction of CT voxels sampled per iteration (random, fixed seed) at each pyramid level.
  sampling_fraction: 0.05

  # Pyramid shrink factors, coarse to fine.
  shrink_factors: [4, 2, 1]

  # Gaussian smoothing per pyramid level, mm (same length as shrink_factors).
  smoothing_sigmas_mm: [2.0, 1.0, 0.0]

  # Regular-step gradient descent initial step (in units of the physical shift scales, ~mm).
  learning_rate: 1.0

  # Stop when the step falls below this (mm-like).
  min_step: 0.0001

  # Maximum iterations per pyramid level.
  iterations: 100

  # After initialisation, the MR box mapped into the CT frame must cover at least this fraction of
  # the smaller of the two boxes, else ImageError.
  min_overlap_fraction: 0.2

  # CT voxels below this HU are left out of the metric mask (air, table); set very low to use all
  # voxels.
  ct_min_hu: -200.0

  # Random seed of the metric sampling (with `threads: 1`, reproducible results).
  seed: 7

  # Threads of the registration (metric and optimiser). 1 (default) gives bit-identical transforms
  # run after run (sample knee: 18 s instead of 11 s on 2 cores); 0 = all cores, faster, but the
  # multi-threaded metric sums differ in the last bits and the optimiser amplifies that (measured
  # on the sample knee: ~1e-3 mm, 0.002 deg between two runs, enough to change a morphed mesh
  # downstream).
  threads: 1

# Interpolator used to resample the MR into the CT grid.
mr_interpolation: "linear"

# User label maps replacing segmentation for the structures they map.
labels:
  - path: "cartilage-labels.nrrd"
    grid: "mr"
    mapping: {"femoral_cartilage": 1, "medial_tibial_cartilage": 2}

# CT bone and MR cartilage/meniscus segmentation.
segmentation:
  # Bone segmentation from CT.
  ct:
    # Lower HU threshold of bone (cancellous and cortical).
    bone_min_hu: 150.0

    # HU of the bone surface for the boundary-layer trim (half-way between soft tissue and
    # cortex); None -> estimated from the image (midpoint of soft-tissue and cortical-bone modes).
    surface_hu: null

    # Radius of the morphological closing that fills thin gaps in the cortex before hole filling,
    # mm (0 = none; slow on big volumes and can bridge bones a few voxels apart).
    closing_mm: 0.0

    # Bone components smaller than this with no seed are dropped, mm^3.
    min_component_mm3: 200.0

  # Cartilage/menisci from MR.
  mr:
    # N4 bias-field correction before classification.
    bias_correction: true

    # Shrink factor of the N4 fit (the field is applied at full resolution).
    bias_shrink: 4

    # Cartilage is searched within this distance of a bone surface (femur, tibia, patella), mm.
    band_mm: 4.0

    # Cartilage intensity window relative to the soft-tissue (muscle) mode.
    cartilage_range: [1.5, 2.7]

    # Voxels next to both bone and cartilage are cartilage down to this relative intensity
    # (partial volume with the dark cortex: midpoint of cortex and cartilage).
    cartilage_bone_edge_min: 1.05

    # Voxels next to both meniscus and cartilage are meniscus up to this relative intensity
    # (midpoint of meniscus and cartilage).
    meniscus_cartilage_edge_max: 1.13

    # Meniscus voxels are darker than this, relative to the soft-tissue mode.
    meniscus_max: 0.6

    # Meniscus voxels lie within this distance of both femur and tibia, mm.
    meniscus_reach_mm: 12.0

    # Smaller connected pieces of a soft structure are dropped, mm^3.
    min_component_mm3: 20.0

  # Label value per structure in the output label map; None -> kneeprep.structures.DEFAULT_LABELS.
  labels: null

surfaces:
  # structure name -> ready surface file (.stl/.vtp/.ply/.obj, mm, specimen frame). A specimen
  # given this way skips images, segment and surfaces.
  files: {}

  # Factor applied to the coordinates of `files` to get mm (0.001 m files: 1000).
  scale: 1.0

  # Surface extraction from labels (smoothing, decimation, repair).
  params:
    # Standard deviation (in voxels, per axis) of the Gaussian applied to the binary mask before
    # marching cubes; 0 = none. Light smoothing (<= 0.6) removes voxel staircases without thinning
    # 2-3-voxel cartilage.
    presmooth_sigma_vox: 0.5

    # Extract the presmoothed surface at the iso-level in [0.3, 0.7] at which the Taubin-smoothed
    # surface encloses the unsmoothed binary's volume (within 0.2 %) instead of at 0.5: the blur
    # takes volume from thin and noisy parts (a noisy 1-2 voxel segmented patellar cartilage lost
    # 4.7 % at 0.5). Thick structures stay at 0.5 at no extra cost.
    volume_matched_level: true

    # Axes whose voxel spacing is finer than this [mm] are meshed on every s-th voxel (s =
    # floor(max_grid_mm / spacing), blur widened to s * presmooth_sigma_vox voxels as anti-alias
    # filter), e.g. a 0.18 mm CT is meshed at 0.36 mm; null = always the full voxel grid. Should
    # stay at or below half of target_edge_mm.
    max_grid_mm: 0.4

    # Mesh smoothing after marching cubes: 'taubin' (lambda/mu, volume preserving low-pass) or
    # 'none'.
    smoothing: "taubin"

    # Number of Taubin lambda/mu iteration pairs.
    smoothing_iterations: 20

    # Taubin shrink step lambda.
    taubin_lambda: 0.5

    # Taubin inflate step mu (|mu| slightly > lambda).
    taubin_mu: -0.53

    # Target mean edge length after decimation [mm]; null = keep the marching-cubes resolution.
    # Never refines.
    target_edge_mm: 0.8

    # Taubin iteration pairs after decimation; they relax the sliver triangles quadric decimation
    # leaves (triangles with a corner below 10 deg: about 2 % -> 0.5 %) at a cost of < 0.01 mm in
    # distance.
    post_smoothing_iterations: 3

    # Keep only the largest connected component of the label (drops stray voxels) before meshing.
    keep_largest_component: true

    # Fill enclosed cavities of the label before meshing (a closed structure gets one outer
    # surface).
    fill_holes: true

    # Repair of a structure whose extracted surface has handles (genus > 0, e.g. thin segmented
    # cartilage with pinholes and diagonal gaps through a one-voxel sheet): 'fill_tunnels' adds to
    # the label mask the smallest plugs (one-voxel membranes where each tunnel is narrowest, found
    # by topology-preserving thinning of the box around it, 6-connected foreground) that make it
    # genus 0, then extracts again; structures of genus 0 are not touched. 'none' keeps the
    # label's topology. The report's `topology` entry gives genus before / after, voxels and
    # volume added.
    topology_repair: "none"

    # With topology_repair: plugs are added smallest first while their total volume stays within
    # this fraction of the label's voxel volume; tunnels whose plugs would exceed it are left (and
    # reported).
    topology_max_added_fraction: 0.02

    # With topology_repair: plugs avoid voxels of other labels (thinned away first), so a hole in
    # a cartilage sheet that the bone label fills is capped on the joint side instead of being
    # filled with bone voxels.
    topology_plugs_avoid_labels: true

    # Largest allowed relative change of enclosed volume caused by smoothing and decimation
    # (measured against the marching-cubes surface of the unsmoothed binary, before the final
    # volume restoration); exceeding it raises MeshError.
    max_volume_change: 0.02

landmarks:
  # 3D Slicer markups (.mrk.json), legacy .fcsv or CSV (name,x,y,z) file.
  path: "landmarks.mrk.json"

  # Coordinate system of the file; auto = what the file says (Slicer markups and .fcsv say it; CSV
  # defaults to LPS).
  frame: "auto"

  # Optional 4x4 transform from the landmark frame into the specimen frame.
  to_specimen: null

# Structures to build.
structures: ["femur", "tibia", "patella", "fibula", "femoral_cartilage", "medial_tibial_cartilage", "lateral_tibial_cartilage", "patellar_cartilage", "medial_meniscus", "lateral_meniscus"]

# Hex template morphing onto cartilage and menisci (`side` is taken from `specimen.side`).
mesh:
  # Structures to mesh (kneeprep.structures names).
  structures: ["femoral_cartilage", "medial_tibial_cartilage", "lateral_tibial_cartilage", "patellar_cartilage", "medial_meniscus", "lateral_meniscus"]

  # Knee side; templates are right knees and are mirrored for a left knee.
  side: "right"

  # Frame of the surfaces, giving the anatomical directions used to orient the templates; 'none' =
  # orient by principal axes only (no orientation check).
  frame: "LPS"

  # Explicit anatomical axes (3x3 rows: anterior, superior, subject's right) in the surface frame;
  # overrides 'frame'.
  axes: null

  # Folder of template .vtu/.json files (default: the project's templates/).
  templates_dir: null

  # Processes that mesh the structures in parallel (each structure is meshed independently; the
  # meshes are the same for any value).  0 = automatic: the CPUs this process may use, at most one
  # per structure, or the environment variable KNEEPREP_MESH_WORKERS when set (the Snakemake rule
  # passes its threads); 1 = one after the other.
  workers: 0

  # Rigid + affine ICP iterations.
  icp_iterations: 30

  # Iterated Gaussian-RBF registration steps (kernel width shrinks geometrically).
  nonrigid_iterations: 10

  # First RBF kernel width as a fraction of the template's bounding-box diagonal.
  sigma_start: 0.25

  # Last RBF kernel width in element sizes.
  sigma_end: 2.5

  # Ridge weight of the RBF fit (relative to the kernel's diagonal).
  rbf_regularization: 0.05

  # Fit onto the target: 'columns' (top face slid on the target, columns dropped to the bottom
  # face; cartilage), 'project' (boundary nodes moved onto their target parts in guarded steps;
  # menisci); 'auto' picks by template kind.
  method: "auto"

  # How the articular face of a template goes onto an OPEN articular sheet: 'disk_map' (sheet and
  # template face mapped to the unit disk by harmonic maps with matched boundaries; each node
  # takes the sheet point at its disk position), 'slide' (projected and smoothed on the sheet, rim
  # on the sheet boundary); 'auto' = disk_map for the femoral sheet template, slide for the
  # plates.
  sheet_placement: "auto"

  # Quality-guarded smoothing sweeps with boundary nodes sliding on the target.
  smooth_iterations: 40

  # Largest number of untangling sweeps (Knupp-style penalty on corner Jacobians below beta) run
  # after the fit, before the smoothing.
  untangle_iterations: 40

  # Untangling target beta of each corner Jacobian as a fraction of the product of the element's
  # mean edge lengths (0.05 ~ scaled Jacobian 0.05).
  untangle_beta: 0.05

  # Sweeps of local quality optimisation (trial moves of the nodes of poor elements).
  optimize_iterations: 12

  # Last step: sweeps of least-squares fitting of the bilinear boundary faces to the target (nodes
  # move along their normals so the faces straddle a curved target instead of cutting chords
  # inside it); 0 = nodes stay exactly on the target.
  face_fit_iterations: 3

  # After the face fit: sweeps of a node-by-node search that lowers the largest mesh-to-target
  # distance where a boundary sample is farther than 0.8 x max_max_distance (target features
  # narrower than an element: rounded edges, label-map steps, a rim lip); moves keep every
  # element's quality guard; skipped when the mesh is more than 2 x max_max_distance off
  # somewhere; 0 = off.
  max_fit_iterations: 6

  # After the face fit, before the worst-sample refinement: sweeps of a node-by-node search that
  # raises the scaled Jacobian of the elements below 0.5; boundary nodes may leave the target as
  # long as each of their faces stays within quality_fit_distance of it (where the target's shape
  # caps a corner angle, e.g. a rounded edge between two target parts); no element drops below
  # min(its value, 0.5), no AR above max(its value, max_aspect_ratio); skipped when the mesh is
  # more than 2 x max_max_distance off somewhere; 0 = off.
  quality_fit_iterations: 4

  # mm; the largest face-to-target distance (5 x 5 samples per face) the quality search may leave
  # a face at (a face already farther may not get farther).
  quality_fit_distance: 0.4

  # When a structure's mesh misses a target, the morph is run again from the template with every
  # node jittered by restart_jitter (seeds 1, 2, ...), at most this many times, stopping at the
  # first mesh that meets every target; the mesh with the fewest unmet targets is kept (ties: the
  # earlier) and the report's 'restarts' lists every run.  0 = off.
  restarts: 2

  # mm; standard deviation of the Gaussian jitter of the template's nodes in a restart.
  restart_jitter: 0.001

  # Elements below this scaled Jacobian get their nodes optimised.
  optimize_target: 0.55

  # Largest rotation [deg] the alignment may make away from the anatomical orientation before the
  # template is declared unalignable.
  max_rotation_deg: 45.0

  # Also fit the mirrored template and refuse the morph when the mirror fits much better (wrong
  # knee side).
  check_side: true

  # Largest RMS alignment residual, as a fraction of the target's size, before the fit is declared
  # bad.
  max_fit_rms: 0.12

  # Allowed template->target scale factors (singular values of the affine map).
  scale_range: [0.3, 3.0]

  # Target faces closer than this [mm] to the underlying bone (and facing it) form the deep face.
  bone_distance: 0.8

  # Cartilage/meniscus rim: where the target is thinner than this [mm] the sliver is left out of
  # the mesh so rim elements keep a usable height (reported as volume and target-to-mesh
  # distance).
  rim_thickness: 0.6

  # Menisci: after the projection onto the target the inner-rim nodes slide on the mesh's own
  # inner face (no longer on the target's inner-rim part, the jagged sliver at the thin wedge tip,
  # on which the later steps bunched them at one end of their column), and where the inner-rim
  # column is lower than this [mm] each cross-section's radial columns are first re-spaced so the
  # inner rim sits where the mesh is this high (at most one column in); a tip left outside counts
  # as volume error.  0 = off (the inner rim follows the target's inner-rim part;
  # kneeprep.geometry.meniscus_rim, docs/meshing.md).
  meniscus_rim_height: 0.6

  # Menisci: after the projection the last this many stations of the posterior horn are laid out
  # again inside the projected mesh, tried only where at least meniscus_horn_min_poor of them are
  # below scaled Jacobian 0.5 and kept only where that removes at least meniscus_horn_min_gain of
  # them and inverts none (horns bent out of shape by the registration: lenhart2015; the pyMSKT
  # and sample menisci are left as they are).  How (meniscus_horn_cap_mode 'auto'): a fanned horn
  # (inner rim much shorter than the periphery, the cap lying along the horn's side) gets a cap
  # across its tip, a little short of it (the tip beyond is left out; the cap nodes slide on the
  # mesh's own cap); another horn keeps its cap and has its last meniscus_horn_keep_stations
  # stations spaced evenly along the inner rim and the periphery.  0 = off (session 5 behaviour;
  # kneeprep.geometry.meniscus_horn, docs/meshing.md, sessions 5 and 6).
  meniscus_horn_stations: 8

  # Menisci: as meniscus_horn_stations, for the anterior horn (0 = off).
  meniscus_horn_stations_anterior: 10

  # Menisci: stations re-spaced at a horn that is not fanned (its cap kept; cap_mode 'auto'); 0 =
  # as many as meniscus_horn_stations(_anterior).
  meniscus_horn_keep_stations: 16

  # Menisci: depth of the horn tip left out, as a fraction of half the width of the last kept
  # station (cap_mode 'axis' and a fanned horn under 'auto'; 'path': the cap's length along the
  # horn's outline as a fraction of the width).
  meniscus_horn_cap: 0.3

  # Menisci: 'auto': 'axis' for a horn fanned out by the registration (its old inner rim shorter
  # than kneeprep.geometry.meniscus_horn.FAN_RATIO x its old periphery over the re-placed
  # stations), else 'keep'; 'axis': the cap across the horn axis, a little short of the tip;
  # 'path': the cap centred on the tip along the horn's outline; 'keep': the old cap, the stations
  # only spaced evenly along the inner rim and the periphery.
  meniscus_horn_cap_mode: "auto"

  # Menisci: the re-placed horn stations' columns are set upright along the horn (the registration
  # leaves them leaning 40-60 deg on lenhart2015), fully from this many stations past the kept one
  # on; 0 = as sampled (also the fallback where upright columns would invert an element).
  meniscus_horn_upright: 3

  # Menisci: a horn is re-placed only where at least this fraction of its re-placed stations'
  # elements are below scaled Jacobian 0.5 after the projection (lenhart2015: posterior 54 / 69 %,
  # medial anterior 18 %; pyMSKT and the sample 0-11 %, the sample's medial anterior horn 18 %,
  # which the gain guard keeps as it is).
  meniscus_horn_min_poor: 0.15

  # Menisci: a horn re-placement is kept only if it removes at least this fraction of the horn's
  # elements below scaled Jacobian 0.5 (and inverts none).
  meniscus_horn_min_gain: 0.1

  # Repair small holes / flipped normals of targets (with a warning in the report) instead of
  # raising MeshError.
  repair: true

  # Closed plate targets (tibial, patellar cartilage) with tunnels through the plate (genus > 0,
  # label-map artefacts) are repaired before the morph: each tunnel is plugged at the plate's own
  # top and bottom levels (kneeprep.geometry.repair), with a warning and 'target_repair' in the
  # report (genus, volume and area added, figures against the original surface); a target that
  # cannot be repaired raises MeshError.  False = the mesh follows the tunnels.
  close_tunnels: false

  # Raise MeshError when a plate target keeps handles after the tunnel repair (handles that do not
  # run through the thickness, or narrower than tunnel_voxel); False = mesh it with them and say
  # so in a warning.
  tunnel_strict: false

  # Grid spacing [mm] of the tunnel repair (columns cast through the plate, plug surfaces).
  tunnel_voxel: 0.3

  # Only tunnels whose cross-section through the plate is at least this [mm^2] are plugged;
  # smaller ones are left (the morph caps the small holes of a plate target for the fit).
  tunnel_min_area: 2.0

  # How far [mm] a tunnel's plug reaches past its edge into the full-thickness plate.
  tunnel_margin: 1.0

  # close_tunnels: also fill the bays of the plate's outline (cracks, notches running in from the
  # rim) narrower than this [mm], plugged like the tunnels (kneeprep.geometry.repair); 0 = none.
  tunnel_bay_width: 0.0

  # Closed plate targets: the articular rim nodes are placed on a clean rim curve (the
  # articular/side boundary's longest closed walk, necks narrower than rim_neck cut, zigzag
  # smoothed over rim_sigma) by an order-keeping arc-length correspondence
  # (kneeprep.geometry.rimline) instead of closest-point sliding along the raw rim line, so they
  # reach the rim's lobes; 'auto' = only when every hole of the articular and deep faces is capped
  # (a target whose tunnels the mesh follows got inverted elements with it), 'always', 'never'.
  # 'rim_line' in the report gives the rim line left more than 2 mm from every rim node
  # (docs/meshing.md).
  rim_follow: "auto"

  # rim_follow: the deep rim nodes follow the deep rim curve the same way (off: measured worse;
  # they slide on the raw deep rim line).
  rim_follow_deep: false

  # rim_follow: where the rim curve comes back within this distance [mm] of itself after more than
  # 3 x as much arc (a crack, a pinched hole, a lobe narrower than this), the detour is cut off; 0
  # = no cut.
  rim_neck: 1.0

  # rim_follow: Gaussian smoothing width [mm of arc] of the rim curve (the label zigzag); 0 =
  # none.
  rim_sigma: 0.5

  # rim_follow: sweeps of 1-D diffusion of the rim nodes' arc-length parameters toward even
  # spacing along the curve (0 = order-keeping correspondence only).
  rim_even: 20

  # Tibial / patellar plates on an OPEN articular sheet: the articular face is laid out again on
  # the sheet (kneeprep.geometry.plate_relax): rim nodes placed by arc length on the trimmed
  # sheet's clean rim curve, interior nodes by a harmonic map with the template's mean value
  # weights in the sheet's mean plane, lifted onto the sheet; then the columns are rebuilt.  False
  # = closest-point sliding.
  open_plate_relax: true

  # open_plate_relax: necks of the rim curve narrower than this [mm] are cut (a narrow bay of the
  # trimmed sheet is bridged); 0 = none.
  open_plate_neck: 2.0

  # open_plate_relax: Gaussian smoothing width [mm of arc] of the rim curve.
  open_plate_sigma: 0.5

  # open_plate_relax: sweeps of arc-length evening of the rim nodes along the rim curve.
  open_plate_even: 20

  # open_plate_relax: width of the rim cells across the rim in the reference layout of the
  # harmonic map, as a fraction of the template's.
  open_plate_rim_cell: 1.0

  # open_plate_relax: rounds of re-weighting the plane map's edges by their squared plane-to-sheet
  # stretch (edges even on the sheet rather than in the plane); 0 = none.
  open_plate_metric: 3

  # open_plate_relax: the rim sliver is cut at the thickness k x layers x rim spacing /
  # max_aspect_ratio (k = this factor) when that is below rim_thickness (less volume left out); 0
  # = at rim_thickness.
  open_plate_trim_factor: 0.0

  # Plates on an OPEN articular sheet use the template '<structure>_open' of the templates folder
  # when there is one (templates/: medial and lateral tibial cartilage, a finer O-grid: 96 rim
  # cells instead of 72, so the rim sliver can be trimmed thinner at the same aspect ratio;
  # docs/meshing.md); closed targets always use the structure's own template.  False = the own
  # template everywhere.
  open_plate_template: true

  # open_plate_template: open_plate_trim_factor used with the open-sheet template (rim sliver cut
  # at k x layers x rim spacing / max_aspect_ratio when thinner than rim_thickness).
  open_template_trim_factor: 1.5

  # open_plate_template: open_plate_rim_cell used with the open-sheet template (width of the rim
  # cells across the rim in the reference layout, fraction of the template's).
  open_template_rim_cell: 0.6

  # open_plate_template: open_plate_even used with the open-sheet template (sweeps of arc-length
  # evening of the rim nodes; 1000 = nearly even rim spacing, so the layout does not follow which
  # rim nodes the correspondence anchored: 1e-3 mm vertex noise moved the lenhart2015 medial
  # tibial volume by 0.4 points with 20).
  open_template_even: 1000

  # CLOSED plate targets: the articular and / or deep face cut out of the target by its face
  # labels is laid out again like an open sheet (kneeprep.geometry.closed_relax, with the
  # open_plate_* options) instead of sliding; 'off' (measured, no target gained: docs/meshing.md,
  # session 6 closed patellar cartilage).
  closed_plate_relax: "off"

  # Femoral cartilage on a CLOSED target: the articular face is laid out on the target's articular
  # part cut out as a sheet, by the disk map of the open femoral sheet
  # (kneeprep.geometry.closed_femoral), instead of closest-point sliding.  False = sliding.
  closed_sheet_relayout: true

  # Patellar cartilage on a CLOSED target (kneeprep.geometry.closed_patellar): tunnels and bays
  # narrower than closed_patellar_bay_width plugged (as close_tunnels), the rim sliver at
  # closed_patellar_rim_thickness, both faces laid out on the cut-out parts by the closed femoral
  # disk map, rim columns' inner nodes on the side wall; distances and volume then against the
  # plugged target (the report's target_repair has the original's).  On since session 11; False =
  # the sliding fit (docs/meshing.md, sessions 7 and 11).
  closed_patellar_relayout: true

  # closed_patellar_relayout: tunnel_bay_width [mm] used on that path.
  closed_patellar_bay_width: 5.0

  # closed_patellar_relayout: rim_thickness [mm] used on that path.
  closed_patellar_rim_thickness: 0.5

  # Quality target: min scaled Jacobian.
  min_scaled_jacobian: 0.3

  # Quality target: scaled Jacobian of 99 % of the elements.
  scaled_jacobian_p1: 0.5

  # Quality target: max aspect ratio.
  max_aspect_ratio: 10.0

  # Target [mm]: mean boundary-to-target distance.
  max_mean_distance: 0.1

  # Target [mm]: max boundary-to-target distance.
  max_max_distance: 0.5

  # Target: relative volume error.
  max_volume_error: 0.02

# Mesh-quality acceptance thresholds (min scaled Jacobian and max aspect ratio also steer the mesh
# stage unless `mesh` sets its own).
quality:
  # Every element's minimum corner Jacobian must be > this [mm^3].
  min_jacobian: 0.0

  # Every element's scaled Jacobian must be >= this.
  min_scaled_jacobian: 0.3

  # Scaled Jacobian that at least `scaled_jacobian_bulk_fraction` of the elements must reach.
  scaled_jacobian_bulk: 0.5

  # Fraction of elements that must reach `scaled_jacobian_bulk`.
  scaled_jacobian_bulk_fraction: 0.99

  # Every element's aspect ratio (longest / shortest edge) must be <= this.
  max_aspect_ratio: 10.0

  # Optional limit on skew (0 = none, 1 = flat).
  max_skew: null

  # Optional limit on taper.
  max_taper: null

  # Optional limit on face warp angle [deg].
  max_warpage_deg: null

# Ligament bundles: attachments (landmarks, table or atlas), Blankevoort parameters, overrides.
ligaments:
  # landmarks (+ atlas fallback) or table (the table is this specimen's own set, model frame).
  source: "landmarks"

  # Ligament table CSV (lenhart2015 layout, mm). None = the bundled lenhart2015 atlas.
  table: null

  # source=table: slack length from the table's slack_length_mm or from its reference strain
  # column.
  slack_from: "table"

  # Structures to build; None = every library structure with attachments available (ALS and QT
  # only if digitized).
  structures: null

  # Per-structure overrides of library defaults.
  # each entry: <name>: {stiffness, n_bundles, linear_strain, reference_strain, slack_length, damping}
  #   stiffness: k per bundle [N per unit strain].
  #   n_bundles: Number of bundles (fibers) spread over the attachment regions.
  #   linear_strain: e_l, the linear-limit strain [-] (OpenSim transition_strain = 2 e_l).
  #   reference_strain: Strain of every bundle in the reference (imaged) pose [-]; L0 = L_ref/(1+e_ref).
  #   slack_length: Slack length L0 [mm] of every bundle (instead of reference_strain).
  #   damping: c_d [s]: damping force c_d k de/dt while stretching.
  overrides: {}

  # Default e_l (linear-limit strain) [-]; OpenSim transition_strain = 2 e_l = 0.06.
  linear_strain: 0.03

  # Default c_d [s] for all bundles.
  damping: 0.0

  # Map missing attachments from the atlas table (estimated=True).
  atlas: true

  # Atlas bundles: slack lengths from the atlas reference strains in the atlas's reference joint
  # pose (bones placed relative to the femur as in the atlas), not in the imaged pose (which may
  # be flexed).
  atlas_reference_pose: true

  # Snap attachment points onto their bone surface (closest point).
  snap: true

  # A landmark farther than this from its bone [mm] is an error.
  snap_max_distance: 5.0

  # Bundles shorter than this in the reference pose [mm] are an error (zero-length ligament).
  min_length: 1.0

# Meniscus material, horn and periphery springs.
menisci:
  # Build menisci (needs OUT/mesh/<meniscus>.vtu).
  enabled: true

  # E of the horn attachment [MPa].
  horn_modulus: 600.0

  # Horn attachment cross-section A [mm^2].
  horn_area: 30.0

  # N springs per horn; k = E A / (N L).
  horn_springs: 37

  # Periphery springs, medial meniscus.
  periphery_springs_medial: 16

  # Periphery springs, lateral meniscus.
  periphery_springs_lateral: 8

  # k per periphery spring [N/mm]; None = E A / (N L) with the horn E and A (assumed).
  periphery_stiffness: null

  # Periphery spring tibial end: bone point closest to the rim node moved this far inferiorly
  # [mm].
  periphery_drop: 5.0

  # Without digitized horn insertions: distance [mm] beyond the horn end cap, along the fibre
  # direction, of the estimated tibial insertion (then snapped to the bone).
  horn_extension: 12.0

  material:
    # MPa, radial.
    E1: 27.5

    # MPa, axial.
    E2: 27.5

    # MPa, circumferential (fiber).
    E3: 125.0

    # -
    nu12: 0.33

    # -
    nu13: 0.1

    # -
    nu23: 0.1

    # MPa
    G12: 12.5

    # MPa
    G13: 2.0

    # MPa
    G23: 2.0

    # Fung scale c [MPa]: W = c/2 (exp(Q) - 1) + volumetric term with Q = E:C0:E / c; the small-
    # strain constants set the initial stiffness for any c.
    c: 1.0

    # tonne/mm^3 (assumed, water-like).
    density: 1e-09

  # Hex integration.
  integration: "reduced"

# Contact pairs and pressure-overclosure laws.
contact:
  cartilage:
    law: "linear"

    # Linear law slope [MPa/mm]; None = elastic foundation from E, nu, thickness.
    stiffness: null

    # Cartilage modulus for the elastic-foundation slope [MPa].
    E: 5.0

    # Cartilage Poisson ratio [-].
    nu: 0.45

    # Combined cartilage thickness of the pair [mm].
    thickness: 4.0

    # Exponential: pressure at zero clearance [MPa].
    p0: 1.0

    # Exponential: clearance at which pressure starts [mm].
    c0: 0.1

    # Tabular: overclosure values [mm], increasing from 0.
    overclosure: []

    # Tabular: pressure values [MPa].
    pressure: []

    # Coulomb friction coefficient.
    friction: 0.01

  meniscus:
    law: "linear"

    # Linear law slope [MPa/mm]; None = elastic foundation from E, nu, thickness.
    stiffness: null

    # Cartilage modulus for the elastic-foundation slope [MPa].
    E: 5.0

    # Cartilage Poisson ratio [-].
    nu: 0.45

    # Combined cartilage thickness of the pair [mm].
    thickness: 4.0

    # Exponential: pressure at zero clearance [MPa].
    p0: 1.0

    # Exponential: clearance at which pressure starts [mm].
    c0: 0.1

    # Tabular: overclosure values [mm], increasing from 0.
    overclosure: []

    # Tabular: pressure values [MPa].
    pressure: []

    # Coulomb friction coefficient.
    friction: 0.01

  # Cartilage pairs to build (tf_medial, tf_lateral, pf).
  pairs: ["tf_medial", "tf_lateral", "pf"]

# Densities and the body held fixed.
materials:
  # tonne/mm^3 (about 1.9 g/cm^3, cortical-bone apparent density).
  bone_density: 1.9e-09

  # Body held fixed (ground).
  fixed_body: "femur"

  # Bone anatomical frames (x anterior, y superior, z = x cross y): identity (surfaces already in
  # an anatomical frame, e.g. lenhart2015), landmarks (femur_medial_epicondyle,
  # femur_lateral_epicondyle, femur_proximal; tibia_medial_plateau, tibia_lateral_plateau,
  # tibia_distal), atlas (rigid ICP to the lenhart2015 bones), auto = landmarks where given, else
  # atlas.
  anatomical_frames: "auto"

  # Explicit 4x4 anatomical frames (model frame, mm) per body, overriding anatomical_frames for
  # those bodies.
  frames: {}

# Load cases (laxity, passive_flexion, gait, dynamic_mri, anterior_laxity_peer), each selected by
# `kind`.
cases:
  - name: "laxity_ap"
    kind: "laxity"
    dof: "ap"
    magnitude: 80.0
    flexion_deg: [0.0, 30.0, 60.0]
  - name: "passive"
    kind: "passive_flexion"
    max_flexion_deg: 90.0

# Conditions (intact, acl_deficient, pcl_residual, hamstrings, explicit changes, sweeps).
conditions:
  - name: "intact"
    preset: "intact"
  - name: "acl_deficient"
    preset: "acl_deficient"
  - name: "pcl"
    preset: "pcl_residual"
    sweep_values: [0.9, 0.5, 0.15]

# Run controls of the bundled explicit solver.
solver:
  # Time step = safety_factor * critical step 2/omega_max of the model.
  safety_factor: 0.8

  # Fixed time step [s]; 0 = computed from the model. A value above the stable step is refused
  # (SolverError) unless mass scaling is used.
  dt: 0.0

  # Upper bound on the increment [s] (keeps soft models and their output smooth). A Step.target_dt
  # above it wins (mass scaling).
  max_dt: 0.001

  # After each output chunk, set dt from the measured contact stiffness (x2 margin) within the
  # contact-free stable step; every increment is still checked and dt reduced if contact stiffens
  # beyond it.
  adaptive_dt: true

  # Refuse a fixed dt above the estimated stable step (False: the user takes responsibility;
  # instability is then caught by the NaN / energy checks).
  check_dt: true

  # Refuse runs that would need more increments than this.
  max_steps: 50000000

  # Signed-distance grid spacing of rigid master surfaces [mm].
  sdf_spacing: 0.5

  # Narrow band around a master surface where the signed distance is exact [mm]; beyond it the
  # grid is clamped. Widened automatically (x1.6 steps, reported in meta) when an initial hex-node
  # overclosure reaches it (interference: shrink).
  sdf_band: 3.0

  # Upper bound on grid cells per master surface; the spacing grows to respect it.
  sdf_max_cells: 6000000

  # Exact culling of contact slave points over time: a point is skipped while its displacement in
  # the master frame since its last signed-distance look-up stays below a certified radius within
  # which it cannot reach the zero-force overclosure, so forces, areas, centres of pressure and
  # energies are those of the unculled run (bit for bit); False = look every point up every
  # increment.
  contact_culling: true

  # Fraction of a slave surface assumed in contact when the time step is estimated before a run;
  # the step is re-checked against the measured contact stiffness during the run and reduced when
  # needed.
  contact_area_fraction: 0.3

  # Regularisation velocity of Coulomb friction [mm/s]: f_t = -mu p A v_t / sqrt(|v_t|^2 + v_r^2).
  friction_velocity: 1.0

  # Gauss-Seidel sweeps when several prescribed motions / actuators are active at once.
  control_sweeps: 4

  # Runaway check: stop when the energy balance error exceeds this fraction of the largest energy
  # term (plus energy_floor). Near the stability limit the balance of central differences
  # oscillates by ~(omega dt)^2/8, so this is a guard against instability, not an accuracy
  # criterion.
  energy_tolerance: 0.5

  # Absolute floor of the energy balance check [N mm].
  energy_floor: 1.0

  # Increments between NaN / energy / stability checks.
  check_interval: 200

  # Hex-node slave points that start inside their master (initial overclosure, e.g. a segmented
  # meniscus overlapping the femoral cartilage in the imaged pose): 'shrink' offsets each one's
  # overclosure and resolves it smoothly over interference_time (Abaqus *CONTACT INTERFERENCE,
  # SHRINK; the work is booked as external work); 'none' applies the full penalty from t = 0.
  interference: "shrink"

  # Time over which initial hex-node overclosures are resolved [s]; 0 = the duration of the first
  # step.
  interference_time: 0.0

  # Models with hex bodies: advance each output chunk in one compiled loop (serial hex kernel);
  # False = the Python-level loop (needed for the threaded hex kernel, used automatically then).
  compiled_hex: true

  # Hex bodies: at every output frame the smallest corner Jacobian of each element is compared
  # with its reference value (reduced integration checks det F at the element centre only, so a
  # corner can invert unseen). 'warn': record the worst ratio, its time and element, and the
  # frames / elements with a negative corner in the results' meta and warn; 'error': stop the run
  # (SolverError) at the first frame with a negative corner; 'off': no check.
  corner_check: "warn"

  # Write a VTU/PVD series next to results.h5.
  write_vtk: true

  # At most this many frames (evenly subsampled) in the VTU series.
  vtk_max_frames: 60

# Measured trials for `kneeprep loop`.
measured:
  - path: "trials/laxity_ap.csv"
    case: "laxity_ap"
    condition: "intact"
    role: "fit"

# Effect overlays written by `kneeprep loop` (overlay.yaml), applied to the assembled model in
# order.
overlays: []
