//! The default layout: cameras side by side over the 3D view on the left, plots and text on the
//! right, the policy's actions and skill codes in tabs of their own (attention maps are for a
//! later issue).

use rerun::blueprint::{
    Blueprint, ContainerLike, Horizontal, Spatial2DView, Spatial3DView, Tabs, TextDocumentView,
    TextLogView, TimePanel, TimeSeriesView, Vertical,
};

use crate::paths;

/// The review layout for an episode with `cameras`, its time panel on `timeline`.
pub fn layout(cameras: &[String], timeline: &str) -> Blueprint {
    let camera_views: Vec<ContainerLike> = cameras
        .iter()
        .map(|c| {
            Spatial2DView::new(c.clone())
                .with_origin(paths::camera(c))
                .into()
        })
        .collect();
    let left = Vertical::new([
        Horizontal::new(camera_views).into(),
        Spatial3DView::new("robot").with_origin(paths::WORLD).into(),
    ])
    .with_row_shares([0.4, 0.6]);
    let plots = Vertical::new([
        TimeSeriesView::new("joint positions (rad), measured and commanded")
            .with_origin("plots/joints/position")
            .into(),
        TimeSeriesView::new("joint velocities (rad/s)")
            .with_origin("plots/joints/velocity")
            .into(),
        Horizontal::new([
            TimeSeriesView::new("gripper (m)")
                .with_origin("plots/gripper")
                .into(),
            TimeSeriesView::new("TCP (m), measured and commanded")
                .with_origin("plots/tcp")
                .into(),
        ])
        .into(),
        Tabs::new([
            TextLogView::new("events").with_origin(paths::EVENTS).into(),
            TextDocumentView::new("episode")
                .with_origin(paths::METADATA)
                .into(),
            TextDocumentView::new("sync report")
                .with_origin(paths::SYNC)
                .into(),
            TimeSeriesView::new("policy")
                .with_origin("plots/policy")
                .into(),
            Vertical::new([
                TimeSeriesView::new("skill codes per level (prior and Stage I encoder)")
                    .with_origin("policy/skill")
                    .into(),
                TimeSeriesView::new("the prior's probability of its skill, per level")
                    .with_origin("policy/skill_probability")
                    .into(),
                TextLogView::new("skill changes")
                    .with_origin(paths::SKILL_TEXT)
                    .into(),
            ])
            .into(),
        ])
        .into(),
    ]);
    Blueprint::new(Horizontal::new([left.into(), plots.into()]).with_column_shares([0.55, 0.45]))
        .with_time_panel(TimePanel::new().with_timeline(timeline.to_owned()))
}
