# conviction-bake: the default pipeline.
# `bake level LEVEL` reads ./pipeline.yaml when no -c is given. Every parameter can be overridden per
# object in the glTF node's extras ({"bake": {"vertex_ao": {"samples": 512}}}) and on the command line
# (--set vertex_ao.samples=512). Unknown keys are errors, so a typo never silently falls back.

# Tags by name glob (fnmatch, case-sensitive), added to the tags a node carries in extras.bake.tags.
#   structural  big static meshes: AO against all structural meshes; welded into occluders
#   rigid       props (the default for untagged meshes): self AO only
#   field       props that darken their surroundings: get an AO field volume (untagged props: by measurement)
#   no_field    props that never get one
#   character   skinned meshes: analytic ellipsoid AO
#   occluder / no_occluder   force an object into or out of the occluder set
tags:
  structural: ["ground*", "building_*", "arcade*", "shop_room*", "wall_*"]
  field: ["stall_*", "table_*", "crate*", "barrel_*", "cart*"]

stages:
  # Per-vertex AO (docs/stages.md, "vertex_ao"): AO = 1 - mean w(t), w(t) = (1 - t/D)^p within D.
  vertex_ao:
    receivers: [rigid, structural]  # tags whose objects are baked
    samples: 256        # rays per receiver per pass: replicates x a power of two (64 fast, 256 medium, 1024 high)
    replicates: 8       # independent replicates per pass, whose spread is the standard error (more: steadier
                        # errors per receiver; fewer: less noise for the same rays)
    distance: 4.0       # cutoff D, world units (metres in the sample level); a number or inf
    falloff: 1.0        # exponent p of (1 - t/D)^p; 0 = binary occlusion within D
    target_error: null  # adaptive, per receiver: keep adding passes to receivers whose standard error (3/N where all replicates agree) exceeds this
    target_rms_error: null  # adaptive, per object: passes for the noisiest receivers until the RMS of the
                            # standard errors over the object is at most this (cheaper for the same RMS)
    max_samples: 1024   # adaptive: cap on rays per receiver
    seed: 0             # Sobol scramble and per-receiver rotations; same seed, same bytes
    inside_threshold: 0.5  # back-face fraction of 16 probe rays above which a point is inside geometry:
                           # least_squares leaves it out; point moves a vertex along its largest face
                           # until free, or fills it from its neighbours; null turns the test off
    method: least_squares  # least_squares: vertex values fitted to AO over the surface (Kavan et al. 2011);
                           # point: AO at each vertex
    points_per_vertex: 4   # least_squares: surface points per receiver, samples / 4 rays each
    regularization: 0.001  # least_squares: smoothness weight (relative to the mean vertex mass)
    check_points: 1024     # held-out points for the representation error (at most; at least 256)
    max_error: 0.05        # representation RMS whose 95% bound above it makes an object too coarse for vertex AO
    coarse: lightmap       # lightmap: bake a too coarse object's AO into the lightmap pages instead; warn

  # Lightmap AO for structural meshes: xatlas charts, conservative texels, footprint sampling, shared pages
  # (OUT/lightmaps/page_<k>.exr, half Y; level.glb gets TEXCOORD_1 and an occlusionTexture PNG).
  lightmap_ao:
    receivers: [structural]
    texels_per_unit: 6.0  # texels per world unit (metres): 17 cm texels
    max_resolution: 1024  # largest side of one object's rectangle; bigger objects are split over pieces of it
    max_texels: null      # most texels per object at texels_per_unit: more lowers its density (warned, flagged)
    max_error: 0.08       # representation RMS above which an object is flagged (bake validate --strict fails)
    page_size: 1024       # side of the shared pages
    padding: 2            # texels around each chart, dilated for bilinear filtering and mips
    denoise: true         # an edge-avoiding filter within each chart, guided by the texels' SE (the noise of
                          # 64 rays reads as mottling on flat floors); the held-out check measures its output
    use_existing_uvs: false  # true: keep the input TEXCOORD_1 islands as charts (rescaled, repacked)
    props_texels_per_unit: 16.0  # density of the props vertex_ao hands over (vertex_ao.coarse: lightmap)
    check_points: 1024    # held-out points for the representation error (bilinear reads against traced AO)
    samples: 64         # rays per texel: its footprint mean's noise (~0.02) stays below what 17 cm texels
                        # represent; texels, not rays, set the error a viewer sees (docs/measurements.md)
    distance: 4.0
    falloff: 1.0
    target_error: null
    target_rms_error: null
    max_samples: 1024
    seed: 0
    inside_threshold: 0.5  # texels whose probe rays hit closed back faces more often are inside geometry and
                           # filled from their chart; rays starting inside are left out of the others

  # AO fields for `field` props (docs/stages.md, "ao_fields"): per node of a grid over the object's bounds grown by
  # D, full-sphere rays against the object alone; OUT/fields/<object>.exr (half RGBA slice atlas, z-major)
  # with a JSON sidecar per object (dims, bounds, transform, encoding A = (sqrt(3) v, Vbar)).
  ao_fields:
    receivers: [field]    # tags whose props always get a field (no_field: never)
    measure: [rigid]      # tags whose props get one when they darken their surroundings by `threshold`
    threshold: 0.05       # AO darkening one voxel from the prop's bounds (worst normal, 2-band)
    voxel_size: 0.25      # largest node spacing, world units
    resolution: null      # or: nodes along the box's longest side (overrides voxel_size)
    max_resolution: 64    # most nodes per axis; bigger boxes get wider voxels (warned)
    samples: 256
    distance: 1.0         # the field's reach D: how far the prop darkens its surroundings (finite)
    falloff: 1.0
    target_error: null
    target_rms_error: null
    max_samples: 1024
    seed: 0
    inside_threshold: 0.1  # nodes whose probe rays hit closed back faces more often are inside the object
                           # and take the mean of their outside neighbours (a node on its surface is not)

  # Level AO volume (docs/stages.md, "level_volume"): the structural meshes' occlusion on sparse bricks of nodes,
  # for props and characters (whatever is not structural reads it); OUT/volume/level_volume.exr + .json.
  level_volume:
    receivers: [rigid, field, character]  # tags of the objects that read it (none: the stage is left out)
    voxel_size: null      # node spacing, world units (null: distance / 8)
    max_nodes: 1048576    # distinct nodes at most: a denser lattice is widened to fit (warned)
    samples: 128
    distance: 4.0         # keep equal to lightmap_ao.distance: the same structural AO quantity
    falloff: 1.0
    target_error: null
    target_rms_error: null
    max_samples: 1024
    seed: 0
    inside_threshold: 0.5  # nodes whose probe rays hit closed back faces more often are invalid (not read)
    check_points: 1024     # held-out points for the representation error
    check_samples: 1024    # rays per held-out point's reference

  # Character AO (docs/stages.md, "character_ao"): ellipsoids on each character's primary bones and the unit sphere's
  # 2-term zonal-harmonics table, OUT/characters/zh_table.exr (one row of float R = a, G = b over
  # x = 1/d^2) and OUT/characters/<character>.json (ellipsoids in bone-local, world and bind space).
  character_ao:
    receivers: [character]
    table_size: 256       # texels over x = sin^2(alpha) = 1/d^2 in [0, 1]
    table_variant: auto   # zh (2-band projection), fit (least squares to the exact form factor), or auto:
                          # whichever is closer to the exact form factor (both errors are reported)
    mapping: cone         # cone: the receiver's exact tangent cone (solid angle); unit_sphere: the talk's
    fit: inertia          # inertia: each part's equivalent ellipsoid of inertia (same volume moments);
                          # cover: the smallest ellipsoid holding `coverage` of its surface area
    coverage: 0.9         # with fit: cover, the fraction of a part's surface area its ellipsoid holds
    min_volume: 0.01      # primary bones: ellipsoids holding at least this share of the character's volume
    bones: []             # or name the primary joints
    check_samples: 256    # Embree rays per point of the error check around each character
    seed: 0

  # Occluders for HZB culling (docs/stages.md, "occluders"): the source pieces the HZB would see past without,
  # welded, buried triangles dropped, simplified and proven conservative, chunks of K triangles ordered for
  # low overdraw. OUT/occluders/occluders.glb + occluders.json.
  occluders:
    sources: [structural, occluder]
    exclude: [no_occluder]
    weld_tolerance: 0.001          # metres: vertices closer than this merge
    select: true                   # keep only the pieces whose absence lets the HZB see farther
    select_views: 96               # sample views at eye height (their own seed: seed + 1)
    select_tile: 16                # sample-view pixels per HZB tile whose cover a piece must complete
    select_share: 0.9              # of the critical pixels, the most per triangle first
    simplify: exact                # exact: coplanar merges only; bounded: within half the tolerance; none
    conservative_tolerance: 0.05   # metres an occluder may stand in front of the visual surface
    chunk_triangles: 128           # K
    drop_buried: true
    proxies: true                  # closed detail costing more than a box occludes as a box inside it
    seed: 0
