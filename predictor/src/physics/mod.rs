//! Flight physics written once: gravity, quadratic drag, Magnus force, spin decay, bounce with
//! restitution and friction. Used by the client's simulator and the physics baseline.
//! OWNER: client helper (to be completed).
