"""The knee model: ligament bundles, articular contact (elastic foundation and finite element),
Grood & Suntay kinematics and quasi-static equilibrium of the secondary degrees of freedom."""
