//! `cel status`: the live stages and services of a domain.

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as StaticPattern;
use shared_types::Domain;

/// One node of a domain as `cel status` shows it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct NodeRow {
    pub name: String,
    pub pid: Option<i32>,
    pub executable: String,
    pub state: &'static str,
}

/// One service of a domain.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ServiceRow {
    pub name: String,
    pub pattern: &'static str,
    pub payload_type: String,
    pub payload_size: usize,
    /// Nodes attached to the service.
    pub nodes: Option<usize>,
}

/// Nodes and services of `domain`.
pub fn collect(domain: &Domain) -> Result<(Vec<NodeRow>, Vec<ServiceRow>), String> {
    let config = domain.iceoryx_config().map_err(|e| e.to_string())?;
    let mut nodes = Vec::new();
    Node::<ipc::Service>::list(&config, |state| {
        let (view_state, details) = match &state {
            NodeState::Alive(v) => ("alive", v.details().clone()),
            NodeState::Dead(v) => ("dead", v.details().clone()),
            NodeState::Inaccessible(_) => ("inaccessible", None),
            NodeState::Undefined(_) => ("undefined", None),
        };
        nodes.push(NodeRow {
            name: details
                .as_ref()
                .map(|d| d.name().as_str().to_string())
                .unwrap_or_else(|| "?".into()),
            pid: details.as_ref().map(|d| d.process_id().value()),
            executable: details
                .as_ref()
                .map(|d| d.executable().to_string())
                .unwrap_or_default(),
            state: view_state,
        });
        CallbackProgression::Continue
    })
    .map_err(|e| format!("cannot list nodes: {e:?}"))?;
    nodes.sort_by(|a, b| a.name.cmp(&b.name));

    let prefix = domain.service_name("");
    let mut services = Vec::new();
    ipc::Service::list(&config, |svc| {
        let name = svc.static_details.name().to_string();
        if !name.starts_with(&prefix) {
            return CallbackProgression::Continue;
        }
        let (pattern, payload_type, payload_size) = match svc.static_details.messaging_pattern() {
            StaticPattern::PublishSubscribe(ps) => {
                let p = ps.message_type_details().payload;
                ("publish-subscribe", p.type_name().to_string(), p.size())
            }
            StaticPattern::Event(_) => ("event", String::new(), 0),
            _ => ("other", String::new(), 0),
        };
        let attached = svc.dynamic_details.as_ref().map(|d| d.nodes.len());
        services.push(ServiceRow {
            name,
            pattern,
            payload_type,
            payload_size,
            nodes: attached,
        });
        CallbackProgression::Continue
    })
    .map_err(|e| format!("cannot list services: {e:?}"))?;
    services.sort_by(|a, b| (a.name.as_str(), a.pattern).cmp(&(b.name.as_str(), b.pattern)));
    Ok((nodes, services))
}
