# One input message the learner rejected (topic `rejections`: reliable, volatile,
# keep_last 1000), published as soon as the learner decided, so that any sender can
# match it to what it sent: `source` names the topic, `task_id` and
# `source_header.stamp` (the rejected message's own header stamp) identify the message.

uint8 SOURCE_TASK = 0           # a TaskDescription (topic `tasks`)
uint8 SOURCE_DEMONSTRATION = 1  # a Demonstration (topic `demonstrations`)
uint8 SOURCE_FIT = 2            # a TaskFit (topic `task_fits`)

std_msgs/Header header          # stamp: when the learner rejected the message
uint8 source                    # SOURCE_TASK, SOURCE_DEMONSTRATION or SOURCE_FIT
string task_id                  # the rejected message's task_id
std_msgs/Header source_header   # the rejected message's header (stamp; frame_id when known)
string reason                   # a reject reason: the engine's REJECT_REASONS or the node's
                                # (malformed_message, queue_overflow)
string message                  # why, in words
