use flightctl::*;
use plant::{PlantOptions, Profile, Rig};
use quad_config::StackConfig;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(1);
    let hover: f64 = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(30.0);
    let sets: Vec<String> = args.iter().skip(3).cloned().collect();
    let mut config = StackConfig::defaults().with_overrides(&sets).unwrap();
    config.gains.mission.hover_s = hover;
    let spec = RunSpec {
        profile: Profile::course(),
        options: PlantOptions {
            seed,
            noise: true,
            rig: Rig::Free,
        },
        config,
        max_ticks: ((hover + 20.0) * 500.0) as u64,
    };
    let t0 = std::time::Instant::now();
    let tr = fly(&spec, |_, _| {});
    let el = t0.elapsed().as_secs_f64();
    let m = tr.metrics();
    println!("{}", serde_json::to_string_pretty(&m).unwrap());
    println!("speed {:.0}x real time", m.sim_time_s / el);
}
