// @ts-check
// The Gallery's IndexedDB database, shared by the page (gallery.js: thumbnails and working
// copies) and the worker (worker.js: the index, one record per photo, written as each photo is
// indexed, read back for the hits a search re-ranks). Stores, each keyed by the photo's key:
//   photos  { key, name, thumb, work, addedAt }   (the page's)
//   rows    { key, row }       the photo's row of the index (stamp, record size and hash, global descriptor)
//   records { key, record }    its packed features, read only to re-rank it
//   meta    "header" -> the index's settings and packing (Index.header()); version 1's "index"
//           (the whole index in one blob) is dropped on opening, its photos indexed again.

export const DB_NAME = "ur2kid-gallery";
const DB_VERSION = 2;

/** @returns {Promise<IDBDatabase>} */
export function openDb() {
  return new Promise((resolve, reject) => {
    const req = indexedDB.open(DB_NAME, DB_VERSION);
    req.onupgradeneeded = (event) => {
      const db = req.result;
      if (event.oldVersion < 1) {
        db.createObjectStore("photos", { keyPath: "key" });
        db.createObjectStore("meta");
      }
      if (event.oldVersion < 2) {
        db.createObjectStore("rows", { keyPath: "key" });
        db.createObjectStore("records", { keyPath: "key" });
      }
    };
    req.onsuccess = () => resolve(req.result);
    req.onerror = () => reject(req.error);
    req.onblocked = () => reject(new Error("the collection is open in an older version of this page in another tab"));
  });
}

/**
 * Runs `op` on the stores of one transaction; resolves with what it returns once committed.
 * @template T
 * @param {IDBDatabase} db @param {string | string[]} stores @param {IDBTransactionMode} mode
 * @param {(t: IDBTransaction) => T} op @returns {Promise<T>}
 */
export function transaction(db, stores, mode, op) {
  return new Promise((resolve, reject) => {
    const t = db.transaction(stores, mode);
    const out = op(t);
    t.oncomplete = () => resolve(out);
    t.onerror = t.onabort = () => reject(t.error || new Error("IndexedDB transaction aborted"));
  });
}

/**
 * One request in its own transaction; resolves with its result once committed.
 * @param {IDBDatabase} db @param {string} store @param {IDBTransactionMode} mode
 * @param {(s: IDBObjectStore) => IDBRequest} op @returns {Promise<any>}
 */
export async function request(db, store, mode, op) {
  const req = await transaction(db, store, mode, (t) => op(t.objectStore(store)));
  return req.result;
}
