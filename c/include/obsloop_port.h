/* A C ABI for an outside loop stage of obsloop: libobsloop_c.a (crate c/, `cargo build --release
 * -p obsloop-c`). It opens a run's loop topics with the contract's QoS and moves the contract's
 * messages (the structs of `obsloop schema --run-id ID --c`) over iceoryx2 shared memory. The
 * header, the tick grid and the wake counter stay the stage's own: see docs/outside-processes.md.
 *
 * Topics are numbered as the contract lists the loop topics. Every call returns < 0 on error and
 * prints one line naming what failed to stderr. */
#ifndef OBSLOOP_PORT_H
#define OBSLOOP_PORT_H

#include <stddef.h>

#define OBSLOOP_TOPIC_STATE 0
#define OBSLOOP_TOPIC_MEASUREMENT 1
#define OBSLOOP_TOPIC_ESTIMATE 2
#define OBSLOOP_TOPIC_CONTROL 3

typedef struct obsloop_stage obsloop_stage;

/* A node `name` in run `run_id`, publishing on `output` and, unless `input` is -1, subscribed to
 * `input`; NULL on error. */
obsloop_stage *obsloop_stage_open(const char *run_id, const char *name, int input, int output);

/* Sends `size` bytes at `msg` (the output topic's struct, `size` its sizeof): 0, or < 0. */
int obsloop_stage_send(obsloop_stage *stage, const void *msg, size_t size);

/* Takes the oldest queued input into `msg` (`size` its sizeof): 1, 0 if none is queued, or < 0. */
int obsloop_stage_receive(obsloop_stage *stage, void *msg, size_t size);

/* The publishers and subscribers `topic` has now (what the tick-0 rule waits for): 0, or < 0. */
int obsloop_stage_ports(obsloop_stage *stage, int topic, size_t *publishers, size_t *subscribers);

/* Drops the ports, the services and the node (their shared memory goes with them). */
void obsloop_stage_close(obsloop_stage *stage);

#endif /* OBSLOOP_PORT_H */
