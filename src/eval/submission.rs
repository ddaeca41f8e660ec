//! The AV2 motion-forecasting challenge submission file (av2-api
//! `datasets/motion_forecasting/eval/submission.py`, `ChallengeSubmission.to_parquet`): one row per
//! (scenario, track, mode) with columns `scenario_id`, `track_id`, `probability` (f64),
//! `predicted_trajectory_x` and `predicted_trajectory_y` (lists of 60 f64). The official loader groups
//! the rows by scenario and track and needs the probabilities of a scenario to sum to 1, so each
//! track's probabilities are renormalised in f64 before writing.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use arrow_array::builder::{Float64Builder, ListBuilder};
use arrow_array::{Array, ArrayRef, Float64Array, ListArray, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

use crate::forecast::{Forecast, Mode};
use crate::scene::FUTURE_STEPS;

/// One track's forecast in a submission.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    pub scenario_id: String,
    pub track_id: String,
    pub forecast: Forecast,
}

fn schema() -> Arc<Schema> {
    let list = || DataType::List(Arc::new(Field::new("item", DataType::Float64, true)));
    Arc::new(Schema::new(vec![
        Field::new("scenario_id", DataType::Utf8, false),
        Field::new("track_id", DataType::Utf8, false),
        Field::new("probability", DataType::Float64, false),
        Field::new("predicted_trajectory_x", list(), false),
        Field::new("predicted_trajectory_y", list(), false),
    ]))
}

/// Writes `predictions` as a challenge submission parquet file. Every forecast must have
/// [`FUTURE_STEPS`] positions per mode, one probability per mode, and a positive probability sum.
pub fn write(path: &Path, predictions: &[Prediction]) -> anyhow::Result<()> {
    let (mut sid, mut tid, mut prob) = (Vec::new(), Vec::new(), Vec::new());
    let mut xs = ListBuilder::new(Float64Builder::new());
    let mut ys = ListBuilder::new(Float64Builder::new());
    for p in predictions {
        let f = &p.forecast;
        let what = || format!("scenario {} track {}", p.scenario_id, p.track_id);
        if f.modes.is_empty() {
            anyhow::bail!("{}: no trajectories", what());
        }
        let total: f64 = f.probabilities().sum();
        // Written so that NaN fails too.
        if total.is_nan() || total <= 0.0 || f.probabilities().any(|p| p.is_nan() || p < 0.0) {
            anyhow::bail!(
                "{}: probabilities must be non-negative with a positive sum",
                what()
            );
        }
        for Mode {
            probability: pr,
            positions: traj,
            ..
        } in &f.modes
        {
            if traj.len() != FUTURE_STEPS {
                anyhow::bail!(
                    "{}: a trajectory has {} steps, expected {FUTURE_STEPS}",
                    what(),
                    traj.len()
                );
            }
            sid.push(p.scenario_id.clone());
            tid.push(p.track_id.clone());
            prob.push(pr / total);
            xs.values()
                .append_slice(&traj.iter().map(|q| q[0]).collect::<Vec<_>>());
            xs.append(true);
            ys.values()
                .append_slice(&traj.iter().map(|q| q[1]).collect::<Vec<_>>());
            ys.append(true);
        }
    }
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(sid)),
        Arc::new(StringArray::from(tid)),
        Arc::new(Float64Array::from(prob)),
        Arc::new(xs.finish()),
        Arc::new(ys.finish()),
    ];
    let batch =
        RecordBatch::try_new(schema(), columns).context("submission: building the record batch")?;
    let file = File::create(path).with_context(|| format!("{}: cannot create", path.display()))?;
    let mut w = ArrowWriter::try_new(file, schema(), None)
        .with_context(|| format!("{}: parquet writer", path.display()))?;
    w.write(&batch)
        .with_context(|| format!("{}: cannot write", path.display()))?;
    w.close()
        .with_context(|| format!("{}: cannot finish", path.display()))?;
    Ok(())
}

/// Reads a submission written by [`write`] (or by av2's `to_parquet`), rows grouped back into one
/// prediction per (scenario, track) in file order.
pub fn read(path: &Path) -> anyhow::Result<Vec<Prediction>> {
    let file = File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .with_context(|| format!("{}: not a parquet file", path.display()))?;
    let mut out: Vec<Prediction> = Vec::new();
    for batch in reader {
        let batch = batch.with_context(|| format!("{}: cannot read", path.display()))?;
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .with_context(|| format!("{}: missing column {name}", path.display()))
        };
        let bad =
            |name: &str| anyhow::anyhow!("{}: column {name} has the wrong type", path.display());
        let sid = col("scenario_id")?
            .as_any()
            .downcast_ref::<StringArray>()
            .ok_or_else(|| bad("scenario_id"))?;
        let tid = col("track_id")?
            .as_any()
            .downcast_ref::<StringArray>()
            .ok_or_else(|| bad("track_id"))?;
        let prob = col("probability")?
            .as_any()
            .downcast_ref::<Float64Array>()
            .ok_or_else(|| bad("probability"))?;
        let list = |name: &str| -> anyhow::Result<ListArray> {
            col(name)?
                .as_any()
                .downcast_ref::<ListArray>()
                .cloned()
                .ok_or_else(|| bad(name))
        };
        let (xs, ys) = (
            list("predicted_trajectory_x")?,
            list("predicted_trajectory_y")?,
        );
        for r in 0..batch.num_rows() {
            let values = |l: &ListArray, name: &str| -> anyhow::Result<Vec<f64>> {
                let v = l.value(r);
                let v = v
                    .as_any()
                    .downcast_ref::<Float64Array>()
                    .ok_or_else(|| bad(name))?;
                Ok(v.values().to_vec())
            };
            let (x, y) = (
                values(&xs, "predicted_trajectory_x")?,
                values(&ys, "predicted_trajectory_y")?,
            );
            if x.len() != FUTURE_STEPS || y.len() != FUTURE_STEPS {
                anyhow::bail!(
                    "{}: row {r} has {} x and {} y values, expected {FUTURE_STEPS}",
                    path.display(),
                    x.len(),
                    y.len()
                );
            }
            let traj: Vec<[f64; 2]> = x.into_iter().zip(y).map(|(a, b)| [a, b]).collect();
            let (s, t) = (sid.value(r), tid.value(r));
            match out.last_mut() {
                Some(p) if p.scenario_id == s && p.track_id == t => {
                    p.forecast.modes.push(Mode::new(prob.value(r), traj));
                }
                _ => out.push(Prediction {
                    scenario_id: s.to_string(),
                    track_id: t.to_string(),
                    forecast: Forecast {
                        agent_id: t.to_string(),
                        modes: vec![Mode::new(prob.value(r), traj)],
                    },
                }),
            }
        }
    }
    Ok(out)
}
