//! The stack's topics the bridge reports from, read like `flightctl topic` reads them: a
//! subscriber no writer waits for, opened once the topic exists.

use super::telemetry::Latest;
use anyhow::Result;
use ipc_types::*;
use std::time::{Duration, Instant};

/// Topics the bridge reads, opened once their writers exist.
pub struct Topics {
    pipeline: String,
    imu: Option<runtime::peek::Peek<ImuCal>>,
    attitude: Option<runtime::peek::Peek<AttitudeEst>>,
    height: Option<runtime::peek::Peek<HeightEst>>,
    setpoint: Option<runtime::peek::Peek<Setpoint>>,
    range: Option<runtime::peek::Peek<Range>>,
    flow: Option<runtime::peek::Peek<Flow>>,
    tried: Option<Instant>,
}

fn newest<T: Message>(p: &Option<runtime::peek::Peek<T>>, into: &mut Option<T>) -> Result<()> {
    if let Some(p) = p {
        while let Some(m) = p.take()? {
            *into = Some(m);
        }
    }
    Ok(())
}

impl Topics {
    pub fn new(pipeline: &str) -> Topics {
        Topics {
            pipeline: pipeline.to_string(),
            imu: None,
            attitude: None,
            height: None,
            setpoint: None,
            range: None,
            flow: None,
            tried: None,
        }
    }

    /// Takes every new sample of each topic, keeping the newest in `l`; (re)tries opening the
    /// topics not open yet once a second (the plant's appear when it starts).
    pub fn read(&mut self, l: &mut Latest) -> Result<()> {
        if self
            .tried
            .is_none_or(|t| t.elapsed() > Duration::from_secs(1))
        {
            self.tried = Some(Instant::now());
            fn open<T: Message>(pl: &str, p: &mut Option<runtime::peek::Peek<T>>) -> Result<()> {
                if p.is_none() {
                    *p = runtime::peek::Peek::<T>::open(pl)?;
                }
                Ok(())
            }
            let pl = self.pipeline.clone();
            open(&pl, &mut self.imu)?;
            open(&pl, &mut self.attitude)?;
            open(&pl, &mut self.height)?;
            open(&pl, &mut self.setpoint)?;
            open(&pl, &mut self.range)?;
            open(&pl, &mut self.flow)?;
        }
        newest(&self.imu, &mut l.imu)?;
        newest(&self.attitude, &mut l.attitude)?;
        newest(&self.height, &mut l.height)?;
        newest(&self.setpoint, &mut l.setpoint)?;
        newest(&self.range, &mut l.range)?;
        newest(&self.flow, &mut l.flow)
    }
}
