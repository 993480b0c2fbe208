//! What the store keeps in memory between transactions: the fits of recent epochs and the trend
//! series, because every ingest reads them again and they never change once committed.
//!
//! In: rows a [`super::StoreTx`] read or wrote, handed over only when it commits. Out: the same
//! values on the next read, without the query. Nothing here is ever a source of truth:
//!
//! - An epoch's field results are written once, with the epoch, and never updated or deleted
//!   (no statement of damwatch does), so a committed epoch's fit is valid for as long as the
//!   database exists. Rows of a transaction that rolls back never reach the memo, so a row id
//!   SQLite hands out again after a rollback cannot meet a stale entry.
//! - A trend series is the comparisons of a structure's accepted epochs against one reference.
//!   The memo records which accepted epochs it covers; every read first lists the structure's
//!   accepted epochs (a small indexed query) and reads only the ones the memo lacks, so epochs
//!   another process stored meanwhile (a `damwatch ingest` beside the daemon) are picked up.
//!   A memo that names an epoch the database no longer has as accepted is dropped and the
//!   series is read whole.
//!
//! Size: fits of at most [`FIT_EPOCHS`] epochs (about 0.5 KB per field each); series as 48
//! bytes per usable field and epoch (10 000 fields over 150 epochs: 72 MB).

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};

use crate::cluster::FieldFit;

/// Committed epochs whose fit is kept: the reference, the previous epoch and a late one.
pub const FIT_EPOCHS: usize = 4;

/// One usable comparison of the trend series.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeriesValue {
    /// Index of the field's id in [`Series::fields`].
    pub field: u32,
    /// Change N (m), angle (gon), offset (m), tilt u (gon), tilt v (gon): the order of
    /// [`super::Metric::ALL`]; NaN where the column is NULL.
    pub values: [f64; 5],
}

/// The comparisons of one accepted epoch against the reference, usable fields only.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesEpoch {
    /// The epoch.
    pub epoch_id: i64,
    /// Its acquisition time as stored (RFC 3339 UTC, fixed width: text order is time order).
    pub acquired_at: String,
    /// Its usable fields, sorted by [`SeriesValue::field`].
    pub values: Vec<SeriesValue>,
}

/// The trend series of a structure against one reference.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    /// Field ids, indexed by [`SeriesValue::field`].
    pub fields: Vec<String>,
    /// Accepted epochs by (acquisition time, id); epochs without a comparison against this
    /// reference (the reference itself, epochs of an earlier reference) have no entry.
    pub epochs: BTreeMap<(String, i64), Arc<SeriesEpoch>>,
    /// Every accepted epoch of the structure this series has taken into account.
    pub covered: Vec<i64>,
}

impl Series {
    /// The index of a field id, added when new.
    pub fn field_index(&mut self, id: &str, index: &mut HashMap<String, u32>) -> u32 {
        if let Some(i) = index.get(id) {
            return *i;
        }
        let i = u32::try_from(self.fields.len()).unwrap_or(u32::MAX);
        self.fields.push(id.to_string());
        index.insert(id.to_string(), i);
        i
    }
}

/// The shared memo of one [`super::Store`].
#[derive(Debug, Default)]
pub struct Memo {
    fits: VecDeque<(i64, Arc<Vec<FieldFit>>)>,
    series: HashMap<(i64, i64), Arc<Series>>,
}

/// One comparison against the reference as written: field id, usable, and the five values as
/// a read would give them back.
pub type Written = (String, bool, [f64; 5]);

/// What one transaction would add to the memo once it commits.
#[derive(Debug, Default)]
pub struct Pending {
    /// Fits read or written.
    pub fits: Vec<(i64, Arc<Vec<FieldFit>>)>,
    /// Series read (with the transaction's own epoch included).
    pub series: Vec<((i64, i64), Arc<Series>)>,
    /// Comparisons against a reference this transaction wrote, by (epoch, reference): the
    /// series of this epoch without reading it back. (field id, usable, values as stored).
    pub written: HashMap<(i64, i64), Vec<Written>>,
}

/// A cloneable handle on the memo.
#[derive(Debug, Clone, Default)]
pub struct SharedMemo(Arc<Mutex<Memo>>);

impl SharedMemo {
    fn lock(&self) -> MutexGuard<'_, Memo> {
        // A panic while the lock was held leaves at worst a missing entry: the data is still
        // consistent, so a poisoned lock is used as it is.
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The fit of a committed epoch, when kept.
    pub fn fit(&self, epoch_id: i64) -> Option<Arc<Vec<FieldFit>>> {
        let mut m = self.lock();
        let k = m.fits.iter().position(|(id, _)| *id == epoch_id)?;
        // Most recently used last.
        let e = m.fits.remove(k)?;
        let f = e.1.clone();
        m.fits.push_back(e);
        Some(f)
    }

    /// The series of (structure, reference), when kept.
    pub fn series(&self, key: (i64, i64)) -> Option<Arc<Series>> {
        self.lock().series.get(&key).cloned()
    }

    /// Takes over what a committed transaction read and wrote.
    pub fn commit(&self, p: Pending) {
        let mut m = self.lock();
        for (id, f) in p.fits {
            m.fits.retain(|(e, _)| *e != id);
            m.fits.push_back((id, f));
            while m.fits.len() > FIT_EPOCHS {
                m.fits.pop_front();
            }
        }
        for (key, s) in p.series {
            // One series per structure: after a rebaseline the old reference's is not read.
            m.series.retain(|k, _| k.0 != key.0);
            m.series.insert(key, s);
        }
    }

    /// Forgets the series of (structure, reference) (it did not match the database).
    pub fn forget_series(&self, key: (i64, i64)) {
        self.lock().series.remove(&key);
    }
}
