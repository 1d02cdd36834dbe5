//! What the method must deliver on the demo shapes (issue 4, 5): diffusion distances that
//! respect the volume, a segmentation that finds the parts, a spectrum shaped like the
//! paper's Figure 3.

use std::path::Path;

use medial_stream::config::JobConfig;
use medial_stream::data::point_set::dist2;
use medial_stream::pipeline::{job, RunOptions};
use medial_stream::stages::diffusion::DiffusionMap;

fn run_demo(dir: &Path, shape: &str, extra: &[&str]) -> std::path::PathBuf {
    let run = dir.join("run");
    let mut sets: Vec<String> = vec![
        format!("job.input=builtin:{shape}"),
        format!("job.run_dir=\"{}\"", run.display()),
        "ingest.builtin_points=2000".into(),
        "eigen.count=40".into(),
        "reconstruct.enabled=false".into(),
    ];
    sets.extend(extra.iter().map(|s| s.to_string()));
    let (cfg, source) = JobConfig::load(None, &sets).unwrap();
    job::run(
        &cfg,
        &source,
        &RunOptions {
            force: false,
            quiet: true,
        },
    )
    .unwrap();
    run
}

fn report(run: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap()
}

/// From a fingertip, points of the same finger are nearer in diffusion distance than points of
/// the neighbouring finger at the same Euclidean distance — the property Euclidean and
/// geodesic distances on the scan lack (the fingers touch, the undersides are missing).
#[test]
fn fingertip_is_nearer_to_its_own_finger_than_to_the_neighbouring_one() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_demo(dir.path(), "hand-missing", &[]);
    let ing = medial_stream::stages::ingest::load(&run).unwrap();
    let ws = medial_stream::stages::sample::load(&run).unwrap();
    let map = DiffusionMap::read(&run.join("06-diffusion/map.f64")).unwrap();
    let truth = ing.truth.unwrap();
    let p = &ing.points.positions;
    // The middle finger (label 3) and its neighbours (2 and 4); the tip is its point of
    // largest y.
    let finger = 3;
    let tip = (0..p.len())
        .filter(|&i| truth[i] == finger)
        .max_by(|&a, &b| p[a][1].total_cmp(&p[b][1]))
        .unwrap();
    let d = map.distances_from(ws.assign[tip] as usize);
    let diff = |i: usize| d[ws.assign[i] as usize];
    let eucl = |i: usize| dist2(p[i], p[tip]).sqrt();
    let (mut wins, mut total) = (0, 0);
    for q in (0..p.len()).filter(|&i| truth[i] == 2 || truth[i] == 4) {
        let same: Vec<f64> = (0..p.len())
            .filter(|&i| truth[i] == finger && (eucl(i) - eucl(q)).abs() < 0.02)
            .map(diff)
            .collect();
        if same.is_empty() {
            continue;
        }
        total += 1;
        let mean = same.iter().sum::<f64>() / same.len() as f64;
        if mean < diff(q) {
            wins += 1;
        }
    }
    assert!(total > 50, "enough comparable points ({total})");
    let frac = wins as f64 / total as f64;
    assert!(
        frac >= 0.95,
        "same finger nearer in only {:.1}% of {total} cases",
        100.0 * frac
    );
}

/// The segmentation finds the hand's parts (ARI against the ground truth) and the spectrum has
/// about one eigenvalue near 1 per part, then falls (paper Figure 3).
#[test]
fn hand_segmentation_agrees_with_the_parts_and_the_spectrum_falls_after_the_parts() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_demo(dir.path(), "hand-missing", &[]);
    let r = report(&run);
    let ari = r["stages"]["segment"]["ari_vs_truth"].as_f64().unwrap();
    assert!(ari >= 0.8, "ARI {ari}");
    let heat_dir = tempfile::tempdir().unwrap();
    let heat = report(&run_demo(
        heat_dir.path(),
        "hand-missing",
        &["kernel.kind=\"heat\""],
    ));
    let heat_ari = heat["stages"]["segment"]["ari_vs_truth"].as_f64().unwrap();
    assert!(
        ari >= heat_ari,
        "medial ARI {ari} below the heat kernel's {heat_ari}"
    );
    let top: Vec<f64> = r["stages"]["eigen"]["top"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    // Six parts: the sixth eigenvalue still near 1, a clear gap after it at t = 160.
    let t = 160.0;
    assert!(
        top[5].powf(t) > 0.3,
        "sixth eigenvalue {} fades too fast",
        top[5]
    );
    assert!(
        top[6].powf(t) < 0.5 * top[5].powf(t),
        "no gap after the sixth eigenvalue: {top:?}"
    );
}

/// Two plates closer than their own thickness: the medial kernel separates them perfectly.
#[test]
fn plates_are_told_apart() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_demo(dir.path(), "plates", &["segment.parts=2"]);
    let ari = report(&run)["stages"]["segment"]["ari_vs_truth"]
        .as_f64()
        .unwrap();
    assert!(ari > 0.99, "ARI {ari}");
}

/// A distance field the run produced can be medialized (`dub.medialize = ["distance_N"]`):
/// `M̂^t` takes weighted means, so the medialized field stays within the field's range; and an
/// unknown name is a config error that lists the fields there are.
#[test]
fn a_distance_field_is_medialized_within_its_range() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_demo(
        dir.path(),
        "hand-missing",
        &["diffusion.sources=[7]", "dub.medialize=[\"distance_7\"]"],
    );
    let field = |file: &str, name: &str| -> Vec<f32> {
        let cloud = medial_stream::io::read_cloud(&run.join(file)).unwrap();
        cloud
            .scalars
            .into_iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("{file} has no {name}"))
            .1
    };
    let d = field("06-diffusion/distance-7.ply", "scalar_distance");
    let m = field("10-medialize/medialized.ply", "scalar_distance_7_medial");
    assert_eq!(d.len(), m.len());
    let (lo, hi) = d
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let slack = 1e-6 * (hi - lo).max(1e-30);
    assert!(m
        .iter()
        .all(|&v| v.is_finite() && v >= lo - slack && v <= hi + slack));
    assert!(m != d, "medializing changed nothing");

    let sets = [
        "job.input=builtin:hand-missing".to_string(),
        format!("job.run_dir=\"{}\"", dir.path().join("bad").display()),
        "ingest.builtin_points=300".into(),
        "dub.medialize=[\"distance_8\"]".into(),
        "diffusion.sources=[7]".into(),
        "eigen.count=10".into(),
        "reconstruct.enabled=false".into(),
    ];
    let (cfg, source) = JobConfig::load(None, &sets).unwrap();
    let opts = RunOptions {
        force: false,
        quiet: true,
    };
    let e = job::run(&cfg, &source, &opts).unwrap_err().to_string();
    assert!(
        e.contains("dub.medialize[0]") && e.contains("distance_7"),
        "{e}"
    );
}
