"""Noise-level benchmark of pose refiners on full 640x480 synthetic RGB-D frames of novel meshes,
and a before/after evaluation of a BOP results file (entry point: `scflow2_training.bench_noise`).

    protocol  the fixed numbers: levels, sizes, seeds, thresholds, the paper's tables
    frames    mesh sources, full-frame synthetic scenes, initial poses and their CSVs
    methods   the rows: initial, scflow2, Open3D ICP / GICP, chains of them
    sweep     per-instance metrics, aggregates, the noise and iteration sweeps, `main`
    report    Markdown / JSON / PNG of the sweeps and of the BOP evaluation
    bop_eval  a BOP results file before / after scflow2 refinement, `main_bop`
    latency   refine's latency per level on the same frames, with ICP, stages and FLOPs
              (`python -m scflow2_training.bench.latency`; latency_report, flops)

Protocol (EVALUATION.md): for each level L the initial pose is the GT pose rotated by exactly
L degrees about a uniform random axis (pivot: object origin) and shifted by exactly L mm in a
uniform random direction (`perturb_pose`), seeded per (base seed, level, instance). Each level's
initial poses are written once as a BOP results CSV (`init_LXX.csv`) and read back, so every
method starts from identical inputs. The same synthetic frame (mesh, GT pose, clutter, sensor
noise) is used for instance i at every level, so the levels are paired.

Metrics (sdk/scflow2/metrics.py): VSD (renders at the estimate and GT with our ray caster
through integer pixel centres, full image size; test depth = the frame's noisy sensor depth;
delta 15 mm; tau 0.05..0.5 d), MSSD, MSPD (over each mesh's symmetries: procedural / registry / user
meshes carry no symmetry annotation, so `symmetry.py` finds them by aligning the mesh with itself;
`--no-symmetries`: identity only), ADD(-S) < 0.1 d, rotation / translation error and the
wall time of each method call. BOP AR = (AR_VSD + AR_MSSD + AR_MSPD) / 3, pooled per level.

Methods are pluggable: a dict name -> callable(frame, T_init) returning a (4, 4) pose, or a
(pose, seconds) pair when the callable reports its own time (used by chained methods that
reuse a cached first stage). Open3D is imported lazily; the ICP rows are skipped with a
warning when it is not installed.

Conventions: metres, T_cam_obj (4, 4) with x_cam = R x_obj + t, OpenCV K, pixel centres at
integer coordinates; CSVs follow the BOP results format (mm).
"""
