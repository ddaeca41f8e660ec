//! A human-readable summary of a scene (what `lanet inspect` prints).

use std::collections::BTreeMap;
use std::fmt;

use super::{AgentCategory, AgentType, ElementClass, RelationKind, Scene};

/// Counts that describe a scene at a glance.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SceneSummary {
    pub scenario_id: String,
    pub city: String,
    pub agents: usize,
    pub agents_by_type: BTreeMap<AgentType, usize>,
    pub agents_by_category: BTreeMap<AgentCategory, usize>,
    /// Agents observed at the current step (those the service forecasts by default).
    pub agents_current: usize,
    pub agents_with_future: usize,
    pub focal_id: Option<String>,
    pub elements_by_class: BTreeMap<ElementClass, usize>,
    pub points: usize,
    pub relations_by_kind: BTreeMap<RelationKind, usize>,
}

impl SceneSummary {
    pub fn of(scene: &Scene) -> Self {
        let mut agents_by_type = BTreeMap::new();
        let mut agents_by_category = BTreeMap::new();
        for a in &scene.agents {
            *agents_by_type.entry(a.agent_type).or_insert(0) += 1;
            *agents_by_category.entry(a.category).or_insert(0) += 1;
        }
        let mut elements_by_class = BTreeMap::new();
        for e in &scene.map.elements {
            *elements_by_class.entry(e.kind.class()).or_insert(0) += 1;
        }
        let mut relations_by_kind = BTreeMap::new();
        for r in &scene.map.relations {
            *relations_by_kind.entry(r.kind).or_insert(0) += 1;
        }
        SceneSummary {
            scenario_id: scene.scenario_id.clone(),
            city: scene.city.clone(),
            agents: scene.agents.len(),
            agents_by_type,
            agents_by_category,
            agents_current: scene
                .agents
                .iter()
                .filter(|a| a.current().is_some())
                .count(),
            agents_with_future: scene.agents.iter().filter(|a| a.future.is_some()).count(),
            focal_id: scene.focal().map(|a| a.id.clone()),
            elements_by_class,
            points: scene.map.num_points(),
            relations_by_kind,
        }
    }
}

fn join<K: fmt::Display>(counts: &BTreeMap<K, usize>) -> String {
    if counts.is_empty() {
        return "none".to_string();
    }
    counts
        .iter()
        .map(|(k, n)| format!("{k} {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

impl fmt::Display for ElementClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl fmt::Display for SceneSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "scenario   {} ({})", self.scenario_id, self.city)?;
        writeln!(
            f,
            "agents     {} ({} observed now, {} with a future; focal: {})",
            self.agents,
            self.agents_current,
            self.agents_with_future,
            self.focal_id.as_deref().unwrap_or("none")
        )?;
        writeln!(f, "  by type      {}", join(&self.agents_by_type))?;
        writeln!(f, "  by category  {}", join(&self.agents_by_category))?;
        let elements: usize = self.elements_by_class.values().sum();
        writeln!(
            f,
            "map        {} elements, {} points",
            elements, self.points
        )?;
        writeln!(f, "  by kind      {}", join(&self.elements_by_class))?;
        let relations: usize = self.relations_by_kind.values().sum();
        write!(
            f,
            "  relations    {} ({})",
            relations,
            join(&self.relations_by_kind)
        )
    }
}
