//! Phase 5: on the plant, against its truth, the tilt correction removes the slant-range height
//! error at ±30°, and the rotation compensation removes the rotation from the flow velocity.
//! Margins are ratios between quantities measured in the same run.

use experiments::heightflow::{
    flow_metrics, flow_run, tilt_metrics, tilt_run, HOLD_H, ROTATION, TRANSLATION,
};
use plant::Profile;
use quad_config::StackConfig;

#[test]
fn tilt_correction_removes_the_slant_range_error_at_30_degrees() {
    let base = StackConfig::defaults();
    for seed in [1, 2] {
        let run = tilt_run(&Profile::course(), &base, seed).unwrap();
        let m = tilt_metrics(&run.recs);
        // the tilts really happened: ≥ 0.5 s in total at ≥ 25°, peak near 30°
        assert!(m.n_at_tilt >= 50, "{m:?}");
        assert!((27.0..40.0).contains(&m.max_tilt_deg), "{m:?}");
        // the uncorrected estimate reads high by what the geometry of the slant range predicts
        assert!(m.predicted_raw > 0.05, "{m:?}");
        assert!(
            (m.mean_raw - m.predicted_raw).abs() < 0.25 * m.predicted_raw,
            "{m:?}"
        );
        // the correction removes it: at tilt, and over the whole hover
        assert!(m.rms_corrected < 0.1 * m.rms_raw, "{m:?}");
        assert!(m.rms_corrected < 0.1 * m.predicted_raw, "{m:?}");
        assert!(m.rms_corrected_all < 0.2 * m.rms_raw_all, "{m:?}");
    }
}

#[test]
fn rotation_compensation_removes_rotation_from_the_flow_velocity() {
    let base = StackConfig::defaults();
    let run = flow_run(&Profile::course(), &base, 1).unwrap();
    let r = flow_metrics(&run.recs, ROTATION);
    let t = flow_metrics(&run.recs, TRANSLATION);
    // the rotation segment rotates: without compensation the error is of the order of ω·h
    assert!(r.rate > 1.0, "{r:?}");
    assert!(r.none > 0.3 * r.rate * HOLD_H, "{r:?}");
    // the write-up's gyro compensation (the stack's default) removes most of it, and the
    // attitude-estimate rate at least halves it
    assert!(r.gyro < 0.2 * r.none, "{r:?}");
    assert!(r.attitude < 0.5 * r.none, "{r:?}");
    // with compensation the rotation segment is about as clean as the translation segment
    assert!(r.gyro < 2.0 * t.gyro, "rotation {r:?} translation {t:?}");
    // translation is really measured: small error against the speed that was flown
    assert!(t.truth > 0.2, "{t:?}");
    assert!(t.gyro < 0.3 * t.truth, "{t:?}");
}
