//! A stage built against another layout of `quad.ImuCal`: what an old binary looks like to the
//! pipeline. It must be refused with an error naming the topic and both versions.

use iceoryx2::prelude::*;
use ipc_types::*;

schema_struct! {
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.ImuCal.v0")]
pub struct OldImuCal {
    pub header: Header,
    pub gyro: [f64; 3],
    pub accel: [f64; 3],
}
}

impl Message for OldImuCal {
    const TOPIC: &'static TopicSpec = &IMU;
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn validate(&self) -> Result<(), Invalid> {
        Ok(())
    }
}

fn main() {
    let args = runtime::CommonArgs {
        pipeline: std::env::args().nth(1).expect("pipeline"),
        clock: runtime::Clock::Lockstep,
        instance: 0,
    };
    let rt = match runtime::Runtime::new(Stage::Attitude, &args) {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("stale-stage: error: {e:#}");
            std::process::exit(1);
        }
    };
    match rt.subscriber::<OldImuCal>(4, 0) {
        Ok(_) => {
            println!("connected");
        }
        Err(e) => {
            eprintln!("stale-stage: error: {e:#}");
            std::process::exit(3);
        }
    }
}
