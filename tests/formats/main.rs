//! The file formats: readers and writers of LAS/LAZ, E57, PTX, PLY, PTS and delimited text,
//! reading in parts, `simulate`, `info` and the PNG pictures. One test binary with a module per
//! part (a test binary links the whole library; fewer binaries build faster).

mod e57_ptx;
mod equivalence;
mod info;
mod las_reader;
mod ply_pts_ascii;
mod render;
mod replay_parts;
mod simulate;
