//! Prints the imperfections a profile draws for a range of seeds (the vehicles of a sweep).
//! `cargo run --release -p plant --example imperfections -- PROFILE FROM TO`
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let p = plant::Profile::named(a.get(1).map_or("indoor", |s| s)).expect("profile");
    let from: u64 = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let to: u64 = a.get(3).and_then(|s| s.parse().ok()).unwrap_or(from + 9);
    for seed in from..=to {
        let v = plant::spread::Imperfections::draw(&p, seed);
        let k: Vec<String> = v
            .kappa
            .iter()
            .map(|k| format!("{:+.1}%", (k / p.motor.kappa - 1.0) * 100.0))
            .collect();
        let t: Vec<String> = v.tau.iter().map(|t| format!("{:.1}", t[0] * 1e3)).collect();
        println!(
            "seed {seed:>3}: CoM ({:+.1}, {:+.1}) mm  kappa [{}]  tau_up [{}] ms",
            v.com.x * 1e3,
            v.com.y * 1e3,
            k.join(" "),
            t.join(" ")
        );
    }
}
