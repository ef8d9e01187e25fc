//! `experiment all --quick` end to end, in process: every phase on `course` and `indoor` and the
//! robustness grid run, and REPORT.md holds a summary table per plant, every figure it names,
//! and the hash of the inputs it was measured with.

use clap::Parser;
use experiments::cli::ExperimentArgs;

#[derive(Parser)]
struct Top {
    #[command(flatten)]
    args: ExperimentArgs,
}

#[test]
fn every_experiment_runs_and_the_report_names_what_it_measured() {
    let out = std::env::temp_dir().join(format!("quad-all-quick-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let top = Top::parse_from([
        "experiment",
        "all",
        "--quick",
        "--out",
        out.to_str().unwrap(),
    ]);
    let sections = experiments::cli::run(&top.args).expect("every experiment succeeds");
    assert!(sections.len() >= 13, "{} sections", sections.len());
    let report = std::fs::read_to_string(out.join("REPORT.md")).unwrap();
    for plant in ["course", "indoor"] {
        assert!(
            report.contains(&format!("## Summary: plant `{plant}`")),
            "no summary for {plant}"
        );
    }
    assert!(report.contains("## Robustness"), "no robustness section");
    let inputs = experiments::inputs::recorded(&report).expect("the inputs' hash");
    assert_eq!(
        inputs,
        experiments::inputs::hash(&experiments::inputs::repo_root()).unwrap()
    );
    // no section failed, and each figure it names exists
    assert!(!report.contains("(failed)"), "a section failed");
    for line in report.lines().filter(|l| l.starts_with("![")) {
        let path = &line[line.find('(').unwrap() + 1..line.rfind(')').unwrap()];
        assert!(out.join(path).is_file(), "{path} named but not written");
    }
    std::fs::remove_dir_all(&out).unwrap();
}
