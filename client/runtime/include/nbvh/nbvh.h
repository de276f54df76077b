/* nbvh native runtime: C API.
 *
 * Opens a .nbvh bundle (docs/bundle-format.md), validates it completely and answers ray queries on the CPU:
 * closest hit, any hit (occlusion) and raw per-segment network outputs. The semantics are those of the Python
 * reference runtime nbvh.client.query.NeuralBVH (see docs/runtime.md).
 *
 * Conventions
 *  - Arrays of 3-vectors are packed x, y, z (n * 3 floats).
 *  - Every function returns an nbvh_status; on failure nbvh_last_error_message() (thread-local) says what went
 *    wrong. No function throws or aborts on bad input.
 *  - A bundle handle may be used from several threads at once: one query runs on the handle's worker threads,
 *    queries made while it runs each run on their calling thread alone, side by side (up to 8; more wait).
 */
#ifndef NBVH_NBVH_H
#define NBVH_NBVH_H

#include <stddef.h>
#include <stdint.h>

#if defined(_WIN32)
#define NBVH_API
#elif defined(__GNUC__)
#define NBVH_API __attribute__((visibility("default")))
#else
#define NBVH_API
#endif

#ifdef __cplusplus
extern "C" {
#endif

#define NBVH_RUNTIME_VERSION_MAJOR 0
#define NBVH_RUNTIME_VERSION_MINOR 1
#define NBVH_RUNTIME_VERSION_PATCH 0
/** Bundle format major/minor this runtime reads (newer majors are refused, any minor of 1 is read). */
#define NBVH_FORMAT_MAJOR 1
#define NBVH_FORMAT_MINOR 2

/** Status codes. The names returned by nbvh_status_string() for the bundle errors are the `BundleError.code`
 * strings of the Python reader. */
typedef enum nbvh_status {
  NBVH_OK = 0,
  NBVH_ERROR_NOT_A_BUNDLE = 1,     /* "not_a_bundle": bad magic */
  NBVH_ERROR_FUTURE_VERSION = 2,   /* "future_version": format major newer than this runtime */
  NBVH_ERROR_UNSUPPORTED = 3,      /* "unsupported": major 0, unknown tensor dtype */
  NBVH_ERROR_CORRUPT = 4,          /* "corrupt": checksum, structure or value check failed */
  NBVH_ERROR_TRUNCATED = 5,        /* "truncated": empty or shorter than recorded */
  NBVH_ERROR_TOO_LARGE = 6,        /* "too_large": over the caller's size limit */
  NBVH_ERROR_UNREADABLE = 7,       /* "unreadable": cannot open, stat or map the file */
  NBVH_ERROR_INVALID_ARGUMENT = 8, /* "invalid_argument": null pointer, LoD out of range, ... */
  NBVH_ERROR_OUT_OF_MEMORY = 9,    /* "out_of_memory" */
  NBVH_ERROR_INTERNAL = 10         /* "internal": a bug; please report */
} nbvh_status;

/** Stable lower-case name of a status ("ok", "corrupt", ...); "unknown" for values outside the enum. */
NBVH_API const char* nbvh_status_string(nbvh_status status);

/** Message of the last failed call on this thread ("" when none failed yet). Valid until the next failing call
 * on the same thread. */
NBVH_API const char* nbvh_last_error_message(void);

/** Runtime version as "major.minor.patch". */
NBVH_API const char* nbvh_runtime_version(void);

typedef struct nbvh_bundle nbvh_bundle;

/** Convert the fp16 weights once into an owned fp32 buffer (default: evaluate from the fp16 mapping). */
#define NBVH_OPEN_FP32_WEIGHTS 1u
/** Use the portable kernels even where AVX2/FMA/F16C are available (testing, reproducibility across CPUs). */
#define NBVH_OPEN_PORTABLE_KERNELS 2u

typedef struct nbvh_open_options {
  uint32_t threads;   /* worker threads for queries; 0 = hardware threads */
  uint32_t flags;     /* NBVH_OPEN_* bits */
  uint64_t max_bytes; /* refuse larger files (too_large); 0 = default 8 GiB */
} nbvh_open_options;

/** Defaults: threads 0, flags 0, max_bytes 0 (8 GiB). Passing NULL to nbvh_open() means the same. */
NBVH_API nbvh_open_options nbvh_default_open_options(void);

/** Open, memory-map and fully validate a bundle. On success *out owns the handle (release with nbvh_close);
 * on failure *out is set to NULL. */
NBVH_API nbvh_status nbvh_open(const char* path, const nbvh_open_options* options, nbvh_bundle** out);

/** Release a bundle (NULL is ignored). Must not race with queries on the same handle. */
NBVH_API void nbvh_close(nbvh_bundle* bundle);

typedef struct nbvh_bundle_info {
  uint16_t format_major, format_minor;
  uint32_t node_count;
  uint32_t lod_count; /* valid LoDs are 0 .. lod_count-1 (0 coarsest) */
  uint32_t levels, features_per_level, log2_table_size, base_resolution;
  uint32_t points_per_segment, mlp_width, mlp_hidden_layers;
  uint32_t threads;                   /* worker threads the handle uses */
  uint32_t fp32_weights;              /* 1 when the weights were converted to fp32 at open */
  float bounds_min[3], bounds_max[3]; /* root box of the cut BVH, world units */
  float norm_min[3], norm_max[3];     /* normalisation box of the network */
  float depth_epsilon, normal_scale, self_hit_guard;
  uint64_t file_bytes;   /* size of the mapped bundle */
  uint64_t weight_bytes; /* size of the WGHT section */
  uint64_t owned_bytes;  /* heap owned by the handle: fp32 weights (if any) + per-thread scratch */
} nbvh_bundle_info;

NBVH_API nbvh_status nbvh_info(const nbvh_bundle* bundle, nbvh_bundle_info* out);

/** One closest-hit answer (32 bytes). Where there is no hit: hit = 0, t = +inf, normal = albedo = 0. */
typedef struct nbvh_hit {
  float t;         /* ray parameter, in units of |direction| */
  float normal[3]; /* unit normal as predicted (not flipped towards the ray) */
  float albedo[3]; /* linear RGB in [0, 1] */
  uint32_t hit;    /* 1 hit, 0 miss */
} nbvh_hit;

/** Closest hit of n rays o + t d, t in [tmin, tmax].
 *  origins, directions: n*3 floats. tmin, tmax: n floats each, or NULL for 0 and +inf.
 *  lods: n LoDs in 0..lod_count-1, or NULL for the finest (lod_count-1). Any LoD out of range fails the whole
 *  call with NBVH_ERROR_INVALID_ARGUMENT before anything is traced.
 *  Rays with a non-finite origin/direction component, a zero direction or a NaN tmin/tmax miss. */
NBVH_API nbvh_status nbvh_closest_hit(nbvh_bundle* bundle, const float* origins, const float* directions,
                                      const float* tmin, const float* tmax, const int32_t* lods, size_t n,
                                      nbvh_hit* out);

/** Any-hit query: out[i] = 1 when ray i hits within [tmin, tmax] (the same answer as nbvh_closest_hit's hit). */
NBVH_API nbvh_status nbvh_occluded(nbvh_bundle* bundle, const float* origins, const float* directions,
                                   const float* tmin, const float* tmax, const int32_t* lods, size_t n, uint8_t* out);

/** Raw network answers for n chords entry -> exit (world space, n*3 floats each): visibility probability
 *  (n), depth fraction (n), unit normal (n*3), albedo (n*3). Any output pointer may be NULL. */
NBVH_API nbvh_status nbvh_segment_query(nbvh_bundle* bundle, const float* entry, const float* exit, size_t n,
                                        float* visibility, float* depth, float* normal, float* albedo);

/* ---- Scene packages ---------------------------------------------------------------------------------------------
 * A scene package (`nbvh-worker compress --scene-mode per-prototype`, docs/runtime.md "Scenes") is a folder holding
 * `scene.nbvh.json` (the proto3 JSON of nbvh.v1.SceneManifest, proto/nbvh/v1/scene.proto), one .nbvh bundle per
 * neural prototype and one GLB per prototype kept as triangles. A .zip package must be unpacked first.
 *
 * nbvh_scene_open reads the manifest as strictly as the Python reader (nbvh.proto.scene.parse_manifest: unknown
 * fields, wrong types, a prototype index out of range, a transform that is not 16 finite numbers with an affine last
 * row and an invertible linear part, a LoD the prototype lacks, a file outside the package: NBVH_ERROR_CORRUPT;
 * a missing file: NBVH_ERROR_UNREADABLE) and opens every bundle once, fully validated.
 *
 * Queries go through a top-level BVH over the instances' world boxes (each prototype's bounds, grown by 2e-3 of its
 * diagonal, joined with its bundle's root box, under the instance's transform). A ray visits the instances whose box
 * it crosses in order of entry, skipping those it enters after its best hit so far; the instances of one prototype
 * are traced as one batch. Rays enter an instance's frame through the inverse transform, unnormalised, so t is the
 * same number in both frames; normals come back through the inverse transpose, normalised. The closest hit over all
 * instances wins; at an exactly equal t the lower instance index wins. Each instance is drawn at its manifest LoD
 * (the finest when it has none).
 *
 * Prototypes kept as triangles are traced by the caller: this runtime reads no glTF. Install a triangle tracer with
 * nbvh_scene_set_triangle_tracer (nbvh_scene_prototype gives each prototype's GLB path); without one, a query on a
 * package that places kept meshes fails with NBVH_ERROR_INVALID_ARGUMENT.
 *
 * Threads: a query is cut into chunks of rays that run side by side on the scene's own pool (bundle.threads
 * workers, 0 = hardware threads); each bundle is opened with one thread and answers the chunks' batches on their
 * threads. A query made while another runs on the pool runs on its calling thread alone. */

typedef struct nbvh_scene nbvh_scene;

/** How a prototype is stored (the values of nbvh.v1.PrototypeRepresentation). */
typedef enum nbvh_representation {
  NBVH_REPRESENTATION_NEURAL = 1,   /* a .nbvh bundle, traced by this runtime */
  NBVH_REPRESENTATION_TRIANGLES = 2 /* a GLB mesh, traced by the caller's triangle tracer */
} nbvh_representation;

/** Options of nbvh_scene_open: `bundle` applies to every bundle of the package (flags, max_bytes; its `threads` are
 * the scene's, see above); max_manifest_bytes refuses larger manifests (too_large; 0 = 256 MiB). NULL means the
 * defaults. */
typedef struct nbvh_scene_options {
  nbvh_open_options bundle;
  uint64_t max_manifest_bytes;
} nbvh_scene_options;

NBVH_API nbvh_scene_options nbvh_default_scene_options(void);

/** Open the scene package in folder `path`. On success *out owns the handle (release with nbvh_scene_close); on
 * failure *out is NULL and nbvh_last_error_message() names the field, prototype or instance at fault. */
NBVH_API nbvh_status nbvh_scene_open(const char* path, const nbvh_scene_options* options, nbvh_scene** out);

/** Release a scene (NULL is ignored). Must not race with queries on the same handle. */
NBVH_API void nbvh_scene_close(nbvh_scene* scene);

typedef struct nbvh_scene_properties {
  uint32_t prototype_count;
  uint32_t neural_prototypes;   /* of which bundles */
  uint32_t triangle_prototypes; /* of which kept meshes */
  uint32_t instance_count;
  uint32_t tlas_nodes;                /* nodes of the top-level BVH over the instances */
  uint32_t has_triangle_tracer;       /* 1 once nbvh_scene_set_triangle_tracer installed one */
  float bounds_min[3], bounds_max[3]; /* union of the instances' (grown) world boxes */
  uint64_t bundle_bytes;              /* the bundles' files, each once */
  uint64_t owned_bytes;               /* heap of the handle and its bundles' handles */
} nbvh_scene_properties;

NBVH_API nbvh_status nbvh_scene_info(const nbvh_scene* scene, nbvh_scene_properties* out);

typedef struct nbvh_scene_prototype_info {
  const char* name;        /* as in the manifest; valid while the scene is open */
  const char* file;        /* absolute-or-as-given path of its bundle or GLB (the package folder joined with the
                              manifest's relative path); valid while the scene is open */
  uint32_t representation; /* nbvh_representation */
  uint32_t lod_count;      /* the bundle's LoDs; 0 for triangles */
  uint32_t instance_count; /* instances placing it */
  uint32_t reserved;
  float bounds_min[3], bounds_max[3]; /* its triangles' bounds in its own frame (manifest) */
} nbvh_scene_prototype_info;

NBVH_API nbvh_status nbvh_scene_prototype(const nbvh_scene* scene, uint32_t prototype, nbvh_scene_prototype_info* out);

typedef struct nbvh_scene_instance_info {
  uint32_t prototype;
  int32_t lod;          /* the LoD it is drawn at; -1 for a triangle prototype */
  double transform[16]; /* prototype-to-world, row-major, column vectors (p_world = M [p, 1]) */
  double inverse[16];   /* its inverse, as the queries use it */
} nbvh_scene_instance_info;

NBVH_API nbvh_status nbvh_scene_instance(const nbvh_scene* scene, uint32_t instance, nbvh_scene_instance_info* out);

/** The caller's tracer of prototype `prototype`'s triangles (a NBVH_REPRESENTATION_TRIANGLES one): closest hit of
 * n rays in the prototype's frame, t in units of the given directions, within [tmin[i], tmax[i]]; out[i] as
 * nbvh_closest_hit writes it (normal in the prototype's frame, any length; misses: hit = 0). With any_hit set only
 * out[i].hit is read. Return NBVH_OK, or a status that fails the query (its message: "triangle tracer failed").
 * Called on any of the scene's worker threads (or the querying thread), never on two threads at once for one scene. */
typedef nbvh_status (*nbvh_triangle_tracer)(void* user, uint32_t prototype, const float* origins,
                                            const float* directions, const float* tmin, const float* tmax, size_t n,
                                            int any_hit, nbvh_hit* out);

/** Install (or, with NULL, remove) the triangle tracer. Must not race with queries on the same handle. */
NBVH_API nbvh_status nbvh_scene_set_triangle_tracer(nbvh_scene* scene, nbvh_triangle_tracer tracer, void* user);

/** One closest-hit answer of a scene (40 bytes): nbvh_hit's fields in the world frame (normal through the inverse
 * transpose, unit length), and which instance and prototype were hit (UINT32_MAX for both on a miss). */
typedef struct nbvh_scene_hit {
  float t;
  float normal[3];
  float albedo[3];
  uint32_t hit;
  uint32_t instance;
  uint32_t prototype;
} nbvh_scene_hit;

/** Closest hit of n world rays o + t d, t in [tmin, tmax] (NULL: 0 and +inf) over every instance. Rays with a
 * non-finite component, a zero direction or a NaN tmin/tmax miss. */
NBVH_API nbvh_status nbvh_scene_closest_hit(nbvh_scene* scene, const float* origins, const float* directions,
                                            const float* tmin, const float* tmax, size_t n, nbvh_scene_hit* out);

/** Any-hit query over every instance: out[i] = 1 when ray i hits one within [tmin, tmax] (the same answer as
 * nbvh_scene_closest_hit's hit). */
NBVH_API nbvh_status nbvh_scene_occluded(nbvh_scene* scene, const float* origins, const float* directions,
                                         const float* tmin, const float* tmax, size_t n, uint8_t* out);

#ifdef __cplusplus
} /* extern "C" */
#endif

#endif /* NBVH_NBVH_H */
