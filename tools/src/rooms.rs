//! Named room sets, as every tool that takes rooms reads them.

use crossroom_sitl::room::{RoomSet, rc2_group, resolve_room};

/// A room list that does not name rooms.
#[derive(Debug, thiserror::Error)]
pub enum RoomsError {
    /// Nothing named.
    #[error("`{0}` names no room")]
    Empty(String),
    /// An id that is no room.
    #[error("room {id}: {message}")]
    Unknown {
        /// The id.
        id: String,
        /// Why.
        message: String,
    },
}

/// The room ids of `s`: a set name (`rc1`, `rc2`, `rc2-known`, `rc2-dagger`,
/// `rc2-unknown`) or a comma list of ids (`rc1:4,rc2:12,my-room.toml`). Every id is
/// resolved, so a bad one is an error naming it.
pub fn room_list(s: &str) -> Result<Vec<String>, RoomsError> {
    let ids: Vec<String> = match s {
        "rc1" => (0..RoomSet::Rc1.len()).map(|i| format!("rc1:{i}")).collect(),
        "rc2" => (0..RoomSet::Rc2.len()).map(|i| format!("rc2:{i}")).collect(),
        "rc2-known" => rc2_group::TRAINING.map(|i| format!("rc2:{i}")).collect(),
        "rc2-dagger" => rc2_group::DAGGER.map(|i| format!("rc2:{i}")).collect(),
        "rc2-unknown" => rc2_group::UNKNOWN.map(|i| format!("rc2:{i}")).collect(),
        list => list.split(',').map(|x| x.trim().to_string()).filter(|x| !x.is_empty()).collect(),
    };
    if ids.is_empty() {
        return Err(RoomsError::Empty(s.into()));
    }
    for id in &ids {
        resolve_room(id, 0).map_err(|e| RoomsError::Unknown { id: id.clone(), message: e.to_string() })?;
    }
    Ok(ids)
}
