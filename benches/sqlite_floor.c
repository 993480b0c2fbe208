/* The floor of storing one epoch in damwatch's schema: SQLite alone, no driver.
 *
 * Applies the project's migrations (the files given on the command line, in order) to a new
 * database with the store's settings (16 KiB pages, WAL, synchronous = FULL, foreign keys on,
 * 32 MiB page cache), then stores a reference and EPOCHS later epochs of FIELDS fields, each in
 * one transaction: the epoch row, a field result per field, a comparison with the reference and
 * one with the previous epoch per field, and a trend row per field. Every column of those
 * tables is bound as the store binds it (ids, field id, 'ok' statuses, empty reasons, NULL for
 * the C2C detail of unchanged fields, a double for every other number), through one prepared
 * single-row INSERT per table that is reset and re-bound for each row: the least work SQLite
 * can be asked to do for these rows. What it measures is SQLite's own cost of these rows
 * (record building, B-tree and index inserts, foreign-key checks, the WAL write and fsync of
 * the commit, the automatic checkpoint), which no driver can go below.
 *
 * Built and run by benches/sqlite_floor.sh against the SQLite source the store itself links.
 */
#include "sqlite3.h"
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static double now_s(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

static void die(sqlite3 *db, const char *what) {
    fprintf(stderr, "sqlite_floor: %s: %s\n", what, sqlite3_errmsg(db));
    exit(1);
}

static void exec(sqlite3 *db, const char *sql) {
    char *err = NULL;
    if (sqlite3_exec(db, sql, NULL, NULL, &err) != SQLITE_OK) {
        fprintf(stderr, "sqlite_floor: %s\n", err ? err : "error");
        exit(1);
    }
}

static char *slurp(const char *path) {
    FILE *f = fopen(path, "rb");
    if (!f) {
        perror(path);
        exit(1);
    }
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    char *s = malloc((size_t)n + 1);
    if (!s || fread(s, 1, (size_t)n, f) != (size_t)n) {
        perror(path);
        exit(1);
    }
    s[n] = 0;
    fclose(f);
    return s;
}

/* One table's single-row INSERT over all its columns except the row id. */
typedef struct {
    sqlite3_stmt *stmt;
    int ncols;
    char names[128][64];
    char types[128][32];
    /* What each column is bound to, decided once (see column_kind). */
    int kinds[128];
} Insert;

enum { K_EPOCH, K_OTHER, K_REFERENCE, K_STRUCTURE, K_FIELD, K_AGAINST, K_STATUS, K_REASON,
       K_NULL, K_TIME, K_COUNT, K_BOOL, K_DOUBLE };

static int column_kind(const char *n, const char *t) {
    if (!strcmp(n, "epoch_id") || !strcmp(n, "computed_in_epoch_id") ||
        !strcmp(n, "computed_at_epoch_id"))
        return K_EPOCH;
    if (!strcmp(n, "other_epoch_id")) return K_OTHER;
    if (!strcmp(n, "reference_epoch_id")) return K_REFERENCE;
    if (!strcmp(n, "structure_id")) return K_STRUCTURE;
    if (!strcmp(n, "field_id")) return K_FIELD;
    if (!strcmp(n, "against")) return K_AGAINST;
    if (strstr(n, "status")) return K_STATUS;
    if (!strcmp(n, "reason")) return K_REASON;
    if (!strncmp(n, "c2c_", 4)) return K_NULL;
    if (!strcmp(t, "TEXT")) return K_TIME;
    if (!strcmp(t, "BIGINT")) return K_COUNT;
    if (!strcmp(t, "BOOLEAN")) return K_BOOL;
    return K_DOUBLE;
}

static void prepare_insert(sqlite3 *db, const char *table, Insert *ins) {
    char sql[16384];
    snprintf(sql, sizeof sql, "PRAGMA table_info(%s)", table);
    sqlite3_stmt *info;
    if (sqlite3_prepare_v2(db, sql, -1, &info, NULL) != SQLITE_OK) die(db, "table_info");
    ins->ncols = 0;
    while (sqlite3_step(info) == SQLITE_ROW) {
        const char *name = (const char *)sqlite3_column_text(info, 1);
        const char *type = (const char *)sqlite3_column_text(info, 2);
        if (strcmp(name, "id") == 0) continue;
        snprintf(ins->names[ins->ncols], 64, "%s", name);
        snprintf(ins->types[ins->ncols], 32, "%s", type);
        ins->kinds[ins->ncols] = column_kind(name, type);
        ins->ncols++;
    }
    sqlite3_finalize(info);
    int o = snprintf(sql, sizeof sql, "INSERT INTO %s (", table);
    for (int i = 0; i < ins->ncols; i++)
        o += snprintf(sql + o, sizeof sql - (size_t)o, "%s%s", i ? ", " : "", ins->names[i]);
    o += snprintf(sql + o, sizeof sql - (size_t)o, ") VALUES (");
    for (int i = 0; i < ins->ncols; i++)
        o += snprintf(sql + o, sizeof sql - (size_t)o, "%s?", i ? ", " : "");
    snprintf(sql + o, sizeof sql - (size_t)o, ")");
    if (sqlite3_prepare_v3(db, sql, -1, SQLITE_PREPARE_PERSISTENT, &ins->stmt, NULL) != SQLITE_OK)
        die(db, "prepare insert");
}

static unsigned long long rng_state = 88172645463325252ULL;
static double next_double(void) {
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (double)(rng_state >> 11) * (1.0 / 9007199254740992.0);
}

/* Binds one row the way the store does and steps it. Returns the values bound. */
static long insert_row(sqlite3 *db, Insert *ins, long epoch, long other, long reference,
                       const char *field, const char *against) {
    sqlite3_stmt *s = ins->stmt;
    for (int i = 0; i < ins->ncols; i++) {
        int k = i + 1;
        switch (ins->kinds[i]) {
        case K_EPOCH: sqlite3_bind_int64(s, k, epoch); break;
        case K_OTHER: sqlite3_bind_int64(s, k, other); break;
        case K_REFERENCE: sqlite3_bind_int64(s, k, reference); break;
        case K_STRUCTURE: sqlite3_bind_int64(s, k, 1); break;
        case K_FIELD: sqlite3_bind_text(s, k, field, -1, SQLITE_TRANSIENT); break;
        case K_AGAINST: sqlite3_bind_text(s, k, against, -1, SQLITE_STATIC); break;
        case K_STATUS: sqlite3_bind_text(s, k, "ok", -1, SQLITE_STATIC); break;
        case K_REASON: sqlite3_bind_text(s, k, "", -1, SQLITE_STATIC); break;
        case K_NULL: sqlite3_bind_null(s, k); break;
        case K_TIME:
            sqlite3_bind_text(s, k, "2026-12-13T08:00:00.000Z", -1, SQLITE_STATIC);
            break;
        case K_COUNT: sqlite3_bind_int64(s, k, 500); break;
        case K_BOOL: sqlite3_bind_int(s, k, 0); break;
        default: sqlite3_bind_double(s, k, next_double() * 1000.0); break;
        }
    }
    if (sqlite3_step(s) != SQLITE_DONE) die(db, "insert");
    sqlite3_reset(s);
    return ins->ncols;
}

int main(int argc, char **argv) {
    if (argc < 3) {
        fprintf(stderr, "usage: sqlite_floor DB MIGRATION.sql...  (env FIELDS, EPOCHS)\n");
        return 2;
    }
    long fields = getenv("FIELDS") ? atol(getenv("FIELDS")) : 10000;
    long epochs = getenv("EPOCHS") ? atol(getenv("EPOCHS")) : 8;
    const char *path = argv[1];
    char side[4096];
    remove(path);
    snprintf(side, sizeof side, "%s-wal", path);
    remove(side);
    snprintf(side, sizeof side, "%s-shm", path);
    remove(side);

    sqlite3 *db;
    if (sqlite3_open(path, &db) != SQLITE_OK) die(db, "open");
    exec(db, "PRAGMA page_size = 16384; PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL; "
             "PRAGMA foreign_keys = ON; PRAGMA cache_size = -32768;");
    for (int i = 2; i < argc; i++) {
        char *sql = slurp(argv[i]);
        exec(db, sql);
        free(sql);
    }
    exec(db, "INSERT INTO structures (name, config_json, created_at, updated_at) "
             "VALUES ('bench', '{}', '2026-12-13T08:00:00.000Z', '2026-12-13T08:00:00.000Z')");
    sqlite3_stmt *epoch_stmt;
    if (sqlite3_prepare_v2(db,
                           "INSERT INTO epochs (structure_id, file_path, sha256, size_bytes, "
                           "point_count, points_in_fields, density_per_m2, acquired_at, "
                           "acquired_at_source, status, parameters_json, damwatch_version, "
                           "reference_epoch_id, processed_at) VALUES (1, ?, ?, 150000000, "
                           "5000000, 5000000, 500.0, '2026-12-13T08:00:00.000Z', 'file', "
                           "'accepted', '{}', 'bench', ?, '2026-12-13T08:00:00.000Z')",
                           -1, &epoch_stmt, NULL) != SQLITE_OK)
        die(db, "prepare epoch");

    Insert results, comparisons, trends;
    prepare_insert(db, "field_results", &results);
    prepare_insert(db, "comparisons", &comparisons);
    prepare_insert(db, "field_trends", &trends);

    double later_s = 0.0, later_rows = 0.0, later_values = 0.0;
    printf("| epoch | rows | values | results s | comparisons s | trends s | commit s | total s |\n");
    printf("|---|---|---|---|---|---|---|---|\n");
    for (long e = 1; e <= epochs + 1; e++) {
        char name[64], hash[80];
        snprintf(name, sizeof name, "epoch-%ld.las", e);
        snprintf(hash, sizeof hash, "%064ld", e);
        double t0 = now_s();
        exec(db, "BEGIN IMMEDIATE");
        sqlite3_bind_text(epoch_stmt, 1, name, -1, SQLITE_TRANSIENT);
        sqlite3_bind_text(epoch_stmt, 2, hash, -1, SQLITE_TRANSIENT);
        if (e == 1)
            sqlite3_bind_null(epoch_stmt, 3);
        else
            sqlite3_bind_int64(epoch_stmt, 3, 1);
        if (sqlite3_step(epoch_stmt) != SQLITE_DONE) die(db, "epoch");
        sqlite3_reset(epoch_stmt);
        long rows = 1, values = 17;
        char field[32];
        for (long f = 0; f < fields; f++) {
            snprintf(field, sizeof field, "%03ld_%03ld", f / 200, f % 200);
            values += insert_row(db, &results, e, 0, 1, field, NULL);
            rows++;
        }
        double t1 = now_s();
        if (e > 1) {
            for (long f = 0; f < fields; f++) {
                snprintf(field, sizeof field, "%03ld_%03ld", f / 200, f % 200);
                values += insert_row(db, &comparisons, e, 1, 1, field, "reference");
                values += insert_row(db, &comparisons, e, e - 1, 1, field, "previous");
                rows += 2;
            }
        }
        double t2 = now_s();
        if (e > 1) {
            for (long f = 0; f < fields; f++) {
                snprintf(field, sizeof field, "%03ld_%03ld", f / 200, f % 200);
                values += insert_row(db, &trends, e, 0, 1, field, NULL);
                rows++;
            }
        }
        double t3 = now_s();
        exec(db, "COMMIT");
        double t4 = now_s();
        printf("| %ld | %ld | %ld | %.3f | %.3f | %.3f | %.3f | %.3f |\n", e, rows, values,
               t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0);
        if (e > 1) {
            later_s += t4 - t0;
            later_rows += (double)rows;
            later_values += (double)values;
        }
    }
    if (epochs > 0)
        printf("\nlater epochs, mean: %.3f s, %.0f rows/s, %.0f ns per row, %.1f ns per value "
               "(SQLite %s)\n",
               later_s / (double)epochs, later_rows / later_s, later_s / later_rows * 1e9,
               later_s / later_values * 1e9, sqlite3_libversion());
    sqlite3_close(db);
    return 0;
}
