//! (being written)
use std::sync::Arc;

/// Run until `shutdown`.
pub async fn serve(bridge: Arc<crate::Bridge>, mut shutdown: crate::Shutdown) -> anyhow::Result<()> {
    let _ = bridge;
    let _ = shutdown.changed().await;
    Ok(())
}
